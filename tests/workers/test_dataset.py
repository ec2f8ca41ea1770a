"""From stored records to training arrays: what becomes a positive pair, what is held out."""

import hashlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from curiosity.service.jobs.presets import TrainConfig
from curiosity.workers.data.arrays import Sampler, augment
from curiosity.workers.data.store import eval_data, is_validation, training_data

CFG = TrainConfig(input_size=57, grasp_patch_px=57)  # the two fields the dataset reads


def _png(seed: int) -> tuple[str, bytes]:
    img = np.random.default_rng(seed).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    data = cv2.imencode(".png", img)[1].tobytes()
    return hashlib.sha256(data).hexdigest(), data


def _records(object_ids):
    """A push, a views record of 4 images and a grasp per object; blobs as a dict (it has .get)."""
    rows, blobs, n = [], {}, 0

    def images(k):
        nonlocal n
        out = []
        for _ in range(k):
            sha, data = _png(n)
            blobs[sha] = data
            out.append(SimpleNamespace(sha256=sha))
            n += 1
        return out

    for oid in object_ids:
        meta = {"category": oid.split("-")[0]}
        rows.append(
            SimpleNamespace(
                id=f"p-{oid}",
                kind="push",
                object_id=oid,
                meta=meta,
                images=images(2),
                x_start=0.0,
                y_start=0.1,
                x_final=0.2,
                y_final=0.1,
                z_height=0.01,
            )
        )
        rows.append(
            SimpleNamespace(id=f"v-{oid}", kind="views", object_id=oid, meta=meta, images=images(4))
        )
        rows.append(
            SimpleNamespace(
                id=f"g-{oid}",
                kind="grasp",
                object_id=oid,
                meta=meta,
                images=images(1),
                u=32,
                v=32,
                angle_bin=3,
                success=True,
            )
        )
    return rows, blobs


def test_identity_positives_are_views_of_one_interaction_only():
    objects = [f"box-{i:03d}" for i in range(12)]
    rows, blobs = _records(objects)
    train, val = training_data(rows, blobs, CFG)
    n_val = sum(map(is_validation, objects))
    assert 0 < n_val < len(objects)  # crc32 puts about one object in ten in validation
    # push before/after are push examples, never identity positives: only views make groups
    assert len(train.push_before) == len(objects) - n_val
    assert len(train.identity_images) == 4 * (len(objects) - n_val)
    assert np.bincount(train.identity_groups).tolist() == [4] * (len(objects) - n_val)
    assert train.counts()["identity"] == 4 * (len(objects) - n_val)
    # the auto-encoder sees every stored image once
    assert len(train.ae_images) == 7 * (len(objects) - n_val)
    # a sampled pair: half positives (same views record), half negatives (different records)
    sampler = Sampler(train, {}, 16, seed=0)
    a, b, y = sampler.identity_pairs(16, stage=2, step=0)
    same = train.identity_groups[a] == train.identity_groups[b]
    assert (same == (y == 1)).all() and y.sum() == 0 and (a != b).all()


def test_colour_pairs_one_jitters_the_second_view_of_a_pair_alone():
    """colour_pairs "one": an identity batch's first views keep the colours the camera saw (only
    crop, flip, brightness and contrast change); its second views get the colour jitter, as
    "both" gives it to each. Same seed, same batch either way but for the first view's colour."""
    objects = [f"box-{i:03d}" for i in range(12)]
    train, _ = training_data(*_records(objects), CFG)

    def batch(pairs):
        sampler = Sampler(
            train,
            {},
            8,
            seed=0,
            augment_tasks=("identity",),
            contrastive=True,
            colour_jitter=1.0,
            colour_pairs=pairs,
        )
        return sampler.batch("identity", stage=2, step=0)

    def changed(x, plain):  # per image: does it differ from the plain run's?
        return [not torch.allclose(a, b, atol=1e-4) for a, b in zip(x, plain)]

    plain = Sampler(train, {}, 8, seed=0, augment_tasks=("identity",), contrastive=True)
    plain = plain.batch("identity", stage=2, step=0)
    one, both = batch("one"), batch("both")
    assert not any(changed(one["x"], plain["x"]))
    assert any(changed(both["x"], plain["x"]))
    assert any(changed(one["x2"], plain["x2"]))


def test_eval_data_labels_every_view_by_object_and_category():
    rows, blobs = _records(["box-001", "box-002", "mug-001"])
    ev = eval_data([r for r in rows if r.kind == "views"], blobs, CFG)
    assert ev.images.shape == (12, 57, 57, 3)
    assert (
        ev.object_ids.tolist() == [0] * 4 + [1] * 4 + [2] * 4
        and ev.categories.tolist() == [0] * 8 + [1] * 4
    )
    assert eval_data([], blobs, CFG) is None


def test_augment_keeps_shape_and_type_and_changes_pixels():
    imgs = np.random.default_rng(0).integers(0, 255, (8, 57, 57, 3), dtype=np.uint8)
    out = augment(imgs, np.random.default_rng(1))
    assert out.shape == imgs.shape and out.dtype == np.uint8 and not np.array_equal(out, imgs)
    again = augment(imgs, np.random.default_rng(1))
    assert np.array_equal(
        out, again
    )  # the sampler's generator decides: resumed runs stay identical


def _hue_of(image: np.ndarray) -> float:
    import cv2

    return float(np.median(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)[..., 0]))


def test_colour_jitter_turns_each_images_hue_by_its_own_draw_and_is_off_at_zero():
    """Two augmentations of one red image: without colour jitter both stay red (brightness and
    contrast move, the hue does not); with it their hues differ, each by its own draw."""
    red = np.zeros((2, 32, 32, 3), np.uint8)
    red[..., 0] = 200
    plain = augment(red, np.random.default_rng(3))
    assert {_hue_of(im) for im in plain} == {0.0}
    jittered = augment(red, np.random.default_rng(3), colour=1.0)
    hues = [_hue_of(im) for im in jittered]
    assert hues[0] != hues[1] and any(h != 0.0 for h in hues), hues
    assert np.array_equal(jittered, augment(red, np.random.default_rng(3), colour=1.0))


def test_colour_jitter_at_zero_draws_nothing_more():
    """A config without colour jitter or greyscale samples exactly what it did before the fields
    existed."""
    imgs = np.random.default_rng(0).integers(0, 255, (4, 24, 24, 3), dtype=np.uint8)
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    augment(imgs, a), augment(imgs, b, colour=0.0, grey=0.0, blur=0.0)
    assert a.random() == b.random()


def test_grayscale_turns_a_share_of_the_images_grey_each_by_its_own_draw():
    """At 1 every image comes out grey (its three channels equal); at 0.5 some do and some keep
    their colour; the same generator gives the same images."""
    red = np.zeros((16, 24, 24, 3), np.uint8)
    red[..., 0] = 200

    def grey(im):
        return bool(
            np.array_equal(im[..., 0], im[..., 1]) and np.array_equal(im[..., 1], im[..., 2])
        )

    assert all(grey(im) for im in augment(red, np.random.default_rng(1), grey=1.0))
    half = augment(red, np.random.default_rng(1), grey=0.5)
    assert 0 < sum(grey(im) for im in half) < len(half)
    assert not any(grey(im) for im in augment(red, np.random.default_rng(1)))
    assert np.array_equal(half, augment(red, np.random.default_rng(1), grey=0.5))


def test_blur_softens_a_share_of_the_images_each_by_its_own_draw():
    """A fine checkerboard's sharpness (its Laplacian's spread over its own, which brightness and
    contrast do not move) falls at 1, in some images at 0.5 and in none at 0; the same generator
    gives the same images."""
    board = 64 + 128 * np.kron(np.indices((56, 56)).sum(0) % 2, np.ones((4, 4)))
    images = np.repeat(board[None, ..., None].astype(np.uint8), 16, axis=0).repeat(3, axis=3)

    def sharp(batch):
        grey = batch[..., 0].astype(np.float32)
        return np.array([cv2.Laplacian(im, cv2.CV_32F).std() / im.std() for im in grey])

    def augmented(blur):
        return augment(images, np.random.default_rng(2), min_scale=1.0, blur=blur)

    plain = sharp(augmented(0.0))
    assert sharp(augmented(1.0)).mean() < 0.8 * plain.mean()
    assert np.allclose(plain, plain[0], rtol=1e-3)  # brightness and contrast alone: unmoved
    softened = int((sharp(augmented(0.5)) < 0.95 * plain.min()).sum())
    assert 0 < softened < len(images)
    assert np.array_equal(augmented(0.5), augmented(0.5))


def _orientation_deg(img: np.ndarray) -> float:
    """The direction of the bright line in an image, counterclockwise from +u as seen on screen."""
    v, u = np.nonzero(img[..., 0] > 128)
    x, y = u - u.mean(), -(v - v.mean())  # y up on screen
    return float(
        np.degrees(0.5 * np.arctan2(2 * (x * y).mean(), (x * x).mean() - (y * y).mean())) % 180
    )


def _line_patches() -> tuple[np.ndarray, np.ndarray]:
    """57 px patches of a white bar at 0, 30, 60, 100 and 150 degrees, and their angle bins."""
    patches, bins = [], []
    for theta in (0, 30, 60, 100, 150):
        img = np.zeros((57, 57, 3), np.uint8)
        r = np.radians(theta)
        # inside the circle that turns never reflect into the corners (radius <
        # 57 / 2 * (2 - sqrt 2))
        cv2.line(
            img,
            (int(28 - 15 * np.cos(r)), int(28 + 15 * np.sin(r))),
            (int(28 + 15 * np.cos(r)), int(28 - 15 * np.sin(r))),
            (255, 255, 255),
            3,
        )
        patches.append(img)
        bins.append(theta // 10)
    return np.stack(patches), np.array(bins)


@pytest.mark.parametrize("step_deg", [90, 10])
def test_turned_grasp_patches_keep_their_angle_label_true(step_deg):
    from curiosity.workers.data.arrays import turn_grasps

    patches, bins = _line_patches()
    assert np.allclose([_orientation_deg(p) for p in patches], [0, 30, 60, 100, 150], atol=1.5)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(8):
        turned, new_bins = turn_grasps(patches, bins, rng, step_deg)
        seen.update((new_bins - bins) % 18)
        for img, b in zip(turned, new_bins):
            d = abs(_orientation_deg(img) - 10 * b) % 180
            assert min(d, 180 - d) < 3, (b, _orientation_deg(img))
    assert len(seen) > (2 if step_deg == 90 else 9)  # the label moves by every step the turns allow


@pytest.mark.parametrize("augment", [False, True])
def test_a_turned_heads_patches_all_lie_along_bin_0(augment):
    """TrainConfig.grasp_angles "turned": each grasp patch is turned so that its jaws close along
    bin 0 (a half turn and a mirror, the augmentation, keep them there), and its label is bin 0."""
    from curiosity.workers.data.arrays import to_tensor, turn_to_bin0

    patches, bins = _line_patches()
    x = turn_to_bin0(to_tensor(patches), bins, np.random.default_rng(0) if augment else None)
    for img in x:
        white = (img[0].numpy() > 0).astype(np.uint8)[..., None] * 255
        d = _orientation_deg(np.repeat(white, 3, 2)) % 180
        assert min(d, 180 - d) < 3
