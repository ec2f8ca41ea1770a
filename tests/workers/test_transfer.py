"""The transfer evaluation's protocols on sets made here, where what must happen is known: colour
that alone tells the objects apart stops telling them under the colour shift, a shape that does
keeps telling them, and views that match only their neighbours fail the far-viewpoint protocol."""

import json

import cv2
import numpy as np
import pytest

from curiosity.workers import transfer
from curiosity.workers.evaluate import colour_histogram
from curiosity.workers.network import build_model

HUES = (0, 22, 45, 68, 90, 112, 135, 158)  # OpenCV hue units: eight colours a full turn apart


def make_set(
    images, object_ids, azimuths, categories=None, shapes=None, plain=None
) -> transfer.TransferSet:
    n = len(object_ids)
    object_ids = np.asarray(object_ids)
    return transfer.TransferSet(
        varied=np.asarray(images, np.uint8),
        plain=np.asarray(images if plain is None else plain, np.uint8),
        object_ids=object_ids,
        categories=np.zeros(n, int) if categories is None else np.asarray(categories),
        shapes=object_ids.copy() if shapes is None else np.asarray(shapes),
        azimuth_deg=np.asarray(azimuths, float),
        object_names=tuple(f"o{i}" for i in np.unique(object_ids)),
        category_names=("c0", "c1"),
        meta={},
        fingerprint="test",
    )


def coloured_blobs(rng, hue, n_views, size=48):
    """Views of an object that only its colour identifies: a blob of its hue at a random place and
    size on a grey ground, under a slightly different light each time."""
    out = []
    for _ in range(n_views):
        img = np.full((size, size, 3), 128, np.uint8)
        c = tuple(int(v) for v in rng.integers(12, size - 12, 2))
        colour = cv2.cvtColor(
            np.uint8([[[hue, 200, int(rng.integers(170, 230))]]]), cv2.COLOR_HSV2RGB
        )[0, 0]
        cv2.circle(img, c, int(rng.integers(6, 11)), tuple(int(v) for v in colour), -1)
        out.append(img)
    return out


def striped(rng, angle_deg, n_views, size=48):
    """Views of an object that only its pattern identifies: stripes at its own angle, in a random
    colour each view."""
    y, x = np.mgrid[0:size, 0:size].astype(float)
    out = []
    for _ in range(n_views):
        a = np.radians(angle_deg + rng.uniform(-4, 4))
        t = (np.sin((x * np.cos(a) + y * np.sin(a)) / 2.5 + rng.uniform(0, 6)) > 0).astype(np.uint8)
        colour = cv2.cvtColor(
            np.uint8([[[int(rng.integers(0, 180)), 180, 220]]]), cv2.COLOR_HSV2RGB
        )[0, 0]
        img = np.where(t[..., None] > 0, colour, np.uint8([40, 40, 40])).astype(np.uint8)
        out.append(img)
    return out


def orientation_histogram(images, bins=12):
    """Gradient directions, weighted by strength, of the grey image: blind to colour."""
    out = []
    for im in images:
        g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
        ang = (np.degrees(np.arctan2(gy, gx)) % 180) // (180 / bins)
        out.append(np.bincount(ang.astype(int).ravel(), np.hypot(gx, gy).ravel(), bins))
    return np.array(out)


def _set_of(views_per_object, make, keys, seed=0):
    rng = np.random.default_rng(seed)
    images, objects, az = [], [], []
    for i, key in enumerate(keys):
        images += make(rng, key, views_per_object)
        objects += [i] * views_per_object
        az += list(np.arange(views_per_object) * 360 / views_per_object)
    return make_set(images, objects, az)


def _r1(scores, protocol):
    return scores[protocol]["recall@1"]


def test_colour_that_alone_tells_the_objects_apart_stops_telling_them_under_the_colour_shift():
    ts = _set_of(6, coloured_blobs, HUES)
    images = transfer.protocol_images(ts, 48)
    hist = transfer.score_method(
        {k: colour_histogram(x) for k, x in images.items()}, ts, probe=False
    )
    assert _r1(hist, "as_rendered") >= 0.9
    assert _r1(hist, "colour_shift_varied") <= 0.4 and _r1(hist, "colour_shift_plain") <= 0.4
    # and the paired comparison says so: the histogram as rendered beats itself colour-shifted
    shifted_as_rendered = {"as_rendered": hist["colour_shift_plain"]}
    c = transfer.compare({"as_rendered": hist["as_rendered"]}, shifted_as_rendered)["as_rendered"][
        "recall@1"
    ]
    assert c["verdict"] == "beats" and c["low"] > 0.3


def test_a_pattern_that_tells_the_objects_apart_keeps_telling_them_under_the_colour_shift():
    ts = _set_of(6, striped, (0, 30, 60, 90, 120, 150))
    images = transfer.protocol_images(ts, 48)
    shape = transfer.score_method(
        {k: orientation_histogram(x) for k, x in images.items()}, ts, probe=False
    )
    hist = transfer.score_method(
        {k: colour_histogram(x) for k, x in images.items()}, ts, probe=False
    )
    assert _r1(shape, "as_rendered") >= 0.9 and _r1(shape, "colour_shift_plain") >= 0.9
    assert (
        _r1(hist, "as_rendered") <= 0.5
    )  # each view's colour is its own: colour finds nothing here
    assert transfer.compare(shape, hist)["colour_shift_plain"]["recall@1"]["verdict"] == "beats"


def test_the_colour_shift_is_a_function_of_the_image_index_and_keeps_grey_grey():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8)
    a, b = transfer.colour_shift(images), transfer.colour_shift(images)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(
        transfer.colour_shift(images[:2]), a[:2]
    )  # whatever else is shifted with them
    assert not np.array_equal(a[0], images[0])
    grey = np.full((3, 8, 8, 3), 120, np.uint8)
    g = transfer.colour_shift(grey).astype(int)
    assert (g[..., 0] == g[..., 1]).all() and (g[..., 1] == g[..., 2]).all()  # no hue to turn
    assert len({int(v) for v in g[:, 0, 0, 0]}) == 3  # but each image its own brightness


def test_far_viewpoints_take_a_querys_near_views_out_of_its_gallery():
    # each object: views at 0, 30, 180, 210 degrees; a view looks like its neighbour 30 degrees away
    # and like nothing else, so as rendered every query finds its object and from afar none does
    rng = np.random.default_rng(1)
    feats, objects, az = [], [], []
    for o in range(5):
        side = {0: rng.normal(size=16), 180: rng.normal(size=16)}
        for a in (0, 30, 180, 210):
            feats.append(side[0 if a < 90 else 180] + rng.normal(0, 0.05, 16))
            objects.append(o)
            az.append(a + 7 * o)
    ts = make_set(np.zeros((20, 8, 8, 3)), objects, az)
    near = transfer.near_views(ts)
    assert near.sum(1).tolist() == [2] * 20  # itself and its neighbour
    f = np.array(feats)
    scores = transfer.score_method(
        {"varied": f, "varied_shifted": f, "plain_shifted": f}, ts, probe=False
    )
    assert _r1(scores, "as_rendered") == 1.0 and _r1(scores, "far_viewpoints") <= 0.3
    assert transfer.azimuth_gap(np.array([350.0, 90.0]), np.array([10.0, 300.0])).tolist() == [
        20.0,
        150.0,
    ]


def test_instance_scores_rank_the_gallery_without_the_excluded_views():
    f = np.array([[1, 0], [0.9, 0.1], [0, 1], [0.8, 0.2]], float)
    objs = np.array([0, 0, 1, 1])
    s = transfer.instance_scores(f, objs, ks=(1,))
    assert s["recall@1"].tolist() == [
        1,
        1,
        1,
        0,
    ]  # view 3 sees views 0 and 1 before its own object's view 2
    excluded = np.zeros((4, 4), bool)
    excluded[0, 1] = True  # view 0 may not see view 1: its only positive is gone
    s = transfer.instance_scores(f, objs, excluded, ks=(1,))
    assert np.isnan(s["recall@1"][0]) and s["recall@1"][1:].tolist() == [1, 1, 0]
    # view 3: ranking 1, 0 (the other object), then 2, its own: AP 1/3
    assert s["mAP"][3] == pytest.approx(1 / 3)


def small_set(path, n_objects=6, views=4, size=32, seed=0):
    """A file as `curiosity transfer build` writes one, of coloured blobs: two
    categories of three shapes."""
    rng = np.random.default_rng(seed)
    images = []
    for i in range(n_objects):
        images += coloured_blobs(rng, HUES[i], views, size)
    objects = np.repeat(np.arange(n_objects), views)
    np.savez_compressed(
        path,
        varied=np.array(images),
        plain=np.array(images),
        object_ids=objects,
        categories=objects // 3,
        shapes=objects,
        azimuth_deg=np.tile(np.arange(views) * 360.0 / views, n_objects),
        view=np.tile(np.arange(views), n_objects),
        object_names=np.array([f"o{i}" for i in range(n_objects)]),
        category_names=np.array(["a", "b"]),
        shape_names=np.array([f"s{i}" for i in range(n_objects)]),
        meta=np.array(json.dumps({"format": 1})),
    )
    return path


def test_a_job_without_a_set_says_why_and_computes_nothing(tiny_cfg, tmp_path):
    model = build_model(tiny_cfg)
    assert transfer.job_metrics(model, tiny_cfg, None) == {
        "available": False,
        "reason": transfer.UNSET,
    }
    gone = transfer.job_metrics(model, tiny_cfg, tmp_path / "nowhere.npz")
    assert gone["available"] is False and "nowhere.npz" in gone["reason"]
    (tmp_path / "junk.npz").write_bytes(b"not a set")
    junk = transfer.job_metrics(model, tiny_cfg, tmp_path / "junk.npz")
    assert junk["available"] is False and "not a transfer set" in junk["reason"]


def test_a_job_with_a_set_measures_ours_and_the_baselines_on_every_protocol(tiny_cfg, tmp_path):
    path = small_set(tmp_path / "set.npz")
    model = build_model(tiny_cfg, seed=7)
    m = transfer.job_metrics(model, tiny_cfg, path)
    assert (
        m["available"]
        and m["objects"] == 6
        and m["images"] == 24
        and m["probe_categories"] == ["a", "b"]
    )
    for method in ("ours", "random_init", "colour_histogram", "thumbnail"):
        for protocol in transfer.PROTOCOLS:
            r = m[method][protocol]
            assert set(transfer.METRICS) <= set(r) and len(r["per_object"]["recall@1"]) == 6
            lo, hi = r["intervals"]["recall@1"]
            assert lo <= r["recall@1"] <= hi
        assert "accuracy" in m[method]["probe"]
    assert m["random_init"]["n_runs"] == 3
    assert set(m["comparisons"]) == {"random_init", "colour_histogram", "thumbnail"}
    # the colour histogram finds these objects as rendered, not once their colours are shifted
    hist = m["colour_histogram"]
    assert hist["as_rendered"]["recall@1"] >= 0.9 and hist["colour_shift_varied"]["recall@1"] < 0.6
    assert (
        "as_rendered R@1" in m["verdicts"]["random_init"]
        and "probe" in m["verdicts"]["random_init"]
    )
    json.dumps(m, allow_nan=True)  # what the model row stores (NaN becomes null there)
    # a random root's figures are the same whether computed or remembered
    again = transfer.job_metrics(model, tiny_cfg, path)
    assert again["random_init"]["as_rendered"] == m["random_init"]["as_rendered"]


def test_runs_are_averaged_per_object_and_their_own_figures_kept():
    def run(values):
        return {
            "as_rendered": {
                "per_object": {"recall@1": values},
                "recall@1": float(np.nanmean(values)),
            }
        }

    avg = transfer.average([run([1.0, 0.0, np.nan]), run([0.0, 0.0, np.nan])])
    assert avg["as_rendered"]["per_object"]["recall@1"][:2] == [0.5, 0.0]
    assert np.isnan(avg["as_rendered"]["per_object"]["recall@1"][2]) and avg["n_runs"] == 2
    assert [r["as_rendered"]["recall@1"] for r in avg["runs"]] == [0.5, 0.0]
