"""Models, try-it and analysis pages in a real browser, over one trained model: its tables and
charts, promotion, retrieval thumbnails and the grasp-map overlay, and its unit grids."""

import math
import re
import time

import pytest

from curiosity.service.models.verdicts import said
from tests.service.dashboard.conftest import AUTH, TINY, shape_png, shot, sign_in, wait_job


@pytest.fixture(scope="module")
def model_id(server, api):
    # the cpu preset's network: its units' receptive fields fit inside the crops the page draws
    r = api.post("/jobs/train", json=TINY | {"name": "ours", "preset": "cpu"}, headers=AUTH)
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job_id"])
    assert job["status"] == "succeeded", job["error"]
    return job["model_id"]


@pytest.fixture(scope="module")
def served(server, api, model_id):
    """The model promoted and its retrieval index built (by the UI's promote test, or here)."""
    listing = api.get("/models", headers=AUTH).json()
    if listing["promoted"] != model_id:
        r = api.post(f"/models/{model_id}/promote", headers=AUTH)
        assert r.status_code == 200, r.text
    for job in api.get("/jobs", headers=AUTH).json()["items"]:
        if job["kind"] == "index":
            assert wait_job(api, job["id"])["status"] == "succeeded", job
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        r = api.post(
            "/retrieve?k=3",
            files=[("image", ("q.png", shape_png(6, 1), "image/png"))],
            headers=AUTH,
        )
        if r.status_code == 200 and r.json()["model_id"] == model_id:
            return model_id
        time.sleep(0.3)
    raise TimeoutError(r.text)


def test_models_page_shows_the_tables_and_charts_and_promotes(page, server, api, model_id):
    model = api.get(f"/models/{model_id}", headers=AUTH).json()
    metrics = model["metrics"]
    assert {"ours", "random_init", "colour_histogram"} <= set(metrics)
    sign_in(page, server, hash_="#models")
    page.locator(f"#models-table tr[data-model-id='{model_id}']").wait_for()
    page.wait_for_selector(f"#model-detail[data-model-id='{model_id}']:not([hidden])")
    # the table: a row per features (ours first), values as the API has them
    rows = page.locator("#metrics-table tbody tr")
    methods = [rows.nth(i).get_attribute("data-method") for i in range(rows.count())]
    assert methods[0] == "ours" and set(methods) == {
        k for k, v in metrics.items() if isinstance(v, dict) and "instance" in v
    }
    ours = page.locator("#metrics-table tr[data-method=ours] td")
    assert ours.count() == 11  # R@1, 5, 10, 20, mAP per level, then the probe
    assert ours.nth(0).inner_text() == f"{metrics['ours']['instance']['recall@1'] * 100:.1f}%"
    assert ours.nth(4).inner_text() == f"{metrics['ours']['instance']['mAP'] * 100:.1f}%"
    assert ours.nth(5).inner_text() == f"{metrics['ours']['category']['recall@1'] * 100:.1f}%"
    lo, hi = metrics["ours"]["intervals"]["instance"]["recall@1"]
    assert ours.nth(0).get_attribute("title") == f"95% interval {lo * 100:.1f}% to {hi * 100:.1f}%"
    probe = metrics["ours"]["linear_probe_accuracy"]
    assert ours.nth(10).inner_text() == ("—" if probe is None else f"{probe * 100:.1f}%")
    if probe is None:  # a dash that says why
        assert "no linear probe" in ours.nth(10).get_attribute("title")
    # the comparisons in words, one per baseline and headline figure, whichever way they go
    # (the headline figures against each baseline, then any other figure that loses)
    verdicts = page.locator("#model-verdicts li")
    assert verdicts.count() == sum(len(said(c)) for c in metrics["comparisons"].values())
    first = metrics["comparisons"]["random_init"]["instance"]["recall@1"]
    item = page.locator("#model-verdicts li[data-baseline=random_init]").first
    assert item.get_attribute("data-verdict") == first["verdict"]
    assert item.inner_text().startswith(
        "ours "
        + {
            "beats": "beats",
            "loses": "loses to",
            "inside the noise": "is not distinguishable from",
        }[first["verdict"]]
    )
    # recall@k against the baselines as bar charts: 4 k values x each method, each bar with its
    # value printed above it and its 95% interval as a whisker, labelled axes, a
    # legend of the methods
    names = [m.replace("_", " ") for m in methods]
    for level in ("instance", "category"):
        chart = f"#chart-{level}"
        assert page.locator(f"{chart} svg").is_visible()
        assert page.locator(f"{chart} rect.bar").count() == 4 * len(methods)
        assert page.text_content(f"{chart} .y-label") == f"{level} recall@k (%)"
        assert page.text_content(f"{chart} .x-label").startswith("k ")
        ticks = page.eval_on_selector_all(f"{chart} .y-tick", "ns => ns.map(n => n.textContent)")
        assert ticks == ["0%", "20%", "40%", "60%", "80%", "100%"]
        x_ticks = page.eval_on_selector_all(f"{chart} .x-tick", "ns => ns.map(n => n.textContent)")
        assert x_ticks == ["R@1", "R@5", "R@10", "R@20"]
        assert (
            page.eval_on_selector_all(f"{chart} .legend-entry", "gs => gs.map(g => g.dataset.name)")
            == names
        )
        for m, name in zip(methods, names):
            for k in (1, 5, 10, 20):
                sel = f"[data-series='{name}'][data-group='R@{k}']"
                value = metrics[m][level][f"recall@{k}"]
                assert page.text_content(f"{chart} text.value{sel}") == str(
                    math.floor(value * 100 + 0.5)
                )
                lo, hi = metrics[m]["intervals"][level][f"recall@{k}"]
                whisker = page.locator(f"{chart} path.errorbar{sel}")
                assert whisker.count() == 1
                assert float(whisker.get_attribute("data-low")) == pytest.approx(lo)
                assert float(whisker.get_attribute("data-high")) == pytest.approx(hi)
        assert page.locator(f"{chart} text.value").first.is_visible()
    # the heads' figures with their units and sensible digits, no raw floats
    heads = metrics.get("validation_heads", {})
    if heads.get("push_rmse"):
        parts = page.inner_text("#heads-table tr[data-figure=push_rmse] td").split(", ")
        # a coordinate, 3 figures, its unit
        figure = r"[xyz] (start|final|height) -?[\d.]+(e-?\d+)? (mm|m)"
        assert len(parts) == 5 and all(re.fullmatch(figure, p) for p in parts), parts
    for key, value in heads.items():
        cell = page.locator(f"#heads-table tr[data-figure={key}] td")
        if value is None:
            assert cell.inner_text() == "—" and cell.get_attribute("title"), key
        elif isinstance(value, float):
            assert repr(value) not in cell.inner_text(), key
    # the verification figures, each within the export tolerance
    verification = page.inner_text("#verification-table")
    for figure in ("embed ort vs torch", "grasp ort vs torch", "grasp dense vs patches"):
        assert figure in verification
    assert (
        page.locator("#verification-table .ok").count() >= 3
        and page.locator("#verification-table .bad").count() == 0
    )
    assert "embed.onnx" in page.inner_text("#model-artifacts") and "grasp.onnx" in page.inner_text(
        "#model-artifacts"
    )
    shot(page, "models")

    assert api.get("/models", headers=AUTH).json()["promoted"] is None
    page.click("#model-promote")
    page.wait_for_selector("#model-promoted-badge")
    assert page.is_hidden("#model-promote")
    assert api.get("/models", headers=AUTH).json()["promoted"] == model_id
    assert "promoted" in page.inner_text(f"#models-table tr[data-model-id='{model_id}']")
    shot(page, "models-promoted")


def test_the_model_page_shows_its_provenance(page, server, api, model_id):
    """What the weights are a function of, as the API has it, and whether models
    of its recipe agree."""
    model = api.get(f"/models/{model_id}", headers=AUTH).json()
    p = model["provenance"]
    sign_in(page, server, hash_=f"#models/{model_id}")
    page.wait_for_selector(f"#model-detail[data-model-id='{model_id}']:not([hidden])")
    cell = lambda field: page.locator(f"#provenance-table tr[data-field='{field}'] td")
    assert cell("dataset fingerprint").inner_text() == p["dataset_fingerprint"]
    for field, key in (
        ("records", "records"),
        ("seed", "seed"),
        ("threads", "threads"),
        ("code version", "code_version"),
        ("torch", "torch"),
        ("ONNX Runtime", "onnxruntime"),
        ("weights", "weights_sha256"),
        ("recipe", "recipe"),
    ):
        assert cell(field).inner_text() == str(p[key]), field
    assert f"seed={model['config']['seed']}" in cell("config").get_attribute("title")
    status = model["reproducibility"]["status"]
    assert page.get_attribute("#model-reproducibility", "data-status") == status
    assert page.locator("#model-reproducibility.bad").count() == (status == "differs")
    shot(page, "model-provenance")


def test_try_it_shows_neighbours_and_the_grasp_overlay(page, server, api, served, tmp_path):
    query = tmp_path / "query.png"
    query.write_bytes(
        shape_png(6, 7, size=200)
    )  # larger than one grasp patch: a map of several positions
    expected = api.post(
        "/retrieve?k=6", files=[("image", ("q.png", query.read_bytes(), "image/png"))], headers=AUTH
    ).json()
    grasp = api.post(
        "/graspmap", files=[("image", ("q.png", query.read_bytes(), "image/png"))], headers=AUTH
    ).json()
    sign_in(page, server, hash_="#try")
    page.wait_for_selector("#page-try:not([hidden])")
    page.set_input_files("#try-file", str(query))
    page.fill("#try-k", "6")
    page.click("#try-form button[type=submit]")
    page.wait_for_selector("#try-overlay-img")
    page.wait_for_function(
        "() => { const imgs = [...document.querySelectorAll('#try-neighbors img')];\n"
        "        return imgs.length > 0 && imgs.every(i => i.complete && i.naturalWidth > 0); }"
    )
    shas = page.eval_on_selector_all(
        "#try-neighbors img", "imgs => imgs.map(i => i.dataset.sha256)"
    )
    assert shas == [n["sha256"] for n in expected["neighbors"]] and 1 <= len(shas) <= 6
    scores = page.eval_on_selector_all(
        "#try-neighbors figure", "fs => fs.map(f => Number(f.dataset.score))"
    )
    assert scores == sorted(scores, reverse=True)
    # the overlay: drawn at twice the query's 200 px, with its colour bar beside the image
    size = page.eval_on_selector(
        "#try-overlay-img", "i => i.complete && [i.naturalWidth, i.naturalHeight]"
    )
    assert size[1] == 2 * 200 and size[0] > 2 * 200, size
    assert page.locator("#try-overlay-img").is_visible()
    # shown at its own size (its legend drawn to be read at it), not shrunk to the query's height
    shown = page.eval_on_selector("#try-overlay-img", "i => [i.clientWidth, i.clientHeight]")
    assert shown == size, (shown, size)
    assert "colour bar" in page.inner_text("#try-overlay-key") and "not cover" in page.inner_text(
        "#try-overlay-key"
    )
    best = page.inner_text("#try-best")
    b = grasp["best"]
    assert (
        f"u = {b['u']:.1f} px, v = {b['v']:.1f} px, θ = {b['theta_deg']:g}°, p = {b['p']:.3f}"
        in best
    )
    assert served[:8] in page.inner_text("#try-model")
    shot(page, "try-it")


def test_analysis_is_computed_by_a_job_and_shows_unit_grids(page, server, api, model_id):
    sign_in(page, server, hash_=f"#analysis/{model_id}")
    page.wait_for_selector("#analysis-status[data-status]")
    assert page.get_attribute("#analysis-status", "data-status") in ("missing", "ready")
    page.click("#analysis-compute")
    page.wait_for_selector(
        "#analysis-status:is([data-status=ready], [data-status=failed])", timeout=150_000
    )
    analysis = api.get(f"/models/{model_id}/analysis", headers=AUTH).json()
    assert page.get_attribute("#analysis-status", "data-status") == "ready", page.inner_text(
        "#analysis-job"
    )
    assert analysis["status"] == "ready"
    for layer in ("conv4", "conv5"):
        units = [u for u in analysis["units"] if u["layer"] == layer]
        assert units, layer
        assert page.locator(f".unit[data-layer={layer}]").count() == len(units)
        first = units[0]
        unit = page.locator(f".unit[data-layer={layer}][data-unit='{first['unit']}']")
        assert unit.locator("canvas.tile").count() == len(first["top"])
        assert f"receptive field {first['receptive_field']} px" in unit.inner_text()
    # every crop drawn from its image, with its receptive field outlined
    page.wait_for_function("""() => { const c = [...document.querySelectorAll('canvas.tile')];
        return c.length > 0 && c.every(x => x.dataset.drawn === '1'); }""")
    # the receptive field is outlined in yellow: the pixels along the top edge of its rectangle
    yellow = page.evaluate(
        "() => [...document.querySelectorAll('canvas.tile')].map(c => {\n"
        "        const [x, y, w] = JSON.parse(c.dataset.rect), ctx = c.getContext('2d');\n"
        "        const xs = [...Array(Math.max(1, w - 4)).keys()].map(i => x + 2 + i)"
        ".filter(v => v >= 0 && v < c.width);\n"
        "        const hits = xs.filter(v => { "
        "const [r, g, b] = ctx.getImageData(v, Math.max(0, y), 1, 1).data;\n"
        "                                       return r > 200 && g > 160 && b < 90; });\n"
        "        return xs.length ? hits.length / xs.length : 0; })"
    )
    assert yellow and min(yellow) > 0.8, yellow
    assert page.locator("#analysis-neighbors .nn-row").count() == len(analysis["neighbors"]) > 0
    page.wait_for_function("""() => [...document.querySelectorAll('#analysis-neighbors img')]
        .every(i => i.complete && i.naturalWidth > 0)""")
    shot(page, "analysis")


def test_a_chart_with_no_figures_says_why(page, server, model_id):
    """Held-out objects whose categories have one object each: no category recall can be computed,
    and the chart says so instead of drawing empty axes."""

    def no_categories(route):
        answer = route.fetch()
        model = answer.json()
        for m in model["metrics"].values():
            if isinstance(m, dict) and "category" in m:
                m["category"] = {k: None for k in m["category"]}
        route.fulfill(response=answer, json=model)

    page.route(f"**/models/{model_id}", no_categories)
    sign_in(page, server, hash_="#models")
    page.wait_for_selector(f"#model-detail[data-model-id='{model_id}']:not([hidden])")
    page.wait_for_selector("#chart-category [data-empty=category]")
    assert "two objects or more" in page.inner_text("#chart-category")
    assert page.locator("#chart-instance rect.bar").count() > 0


def test_the_model_page_shows_the_transfer_figures_or_why_there_are_none(
    page, server, model_id, tmp_path
):
    """metrics.transfer as a job computes it (a small set of coloured blobs): a row per protocol,
    ours beside the baselines, and ours against random init in words; without a set, the reason."""
    import json

    from curiosity.service.jobs.presets import make_config
    from curiosity.workers import transfer
    from curiosity.workers.network import build_model
    from tests.workers.conftest import TINY
    from tests.workers.test_transfer import small_set

    cfg = make_config("cpu", **TINY)
    measured = json.loads(
        json.dumps(
            transfer.job_metrics(build_model(cfg, seed=7), cfg, small_set(tmp_path / "s.npz")),
            allow_nan=True,
        ).replace("NaN", "null")
    )
    shown = {"transfer": measured}

    def with_transfer(route):
        answer = route.fetch()
        model = answer.json()
        model["metrics"]["transfer"] = shown["transfer"]
        route.fulfill(response=answer, json=model)

    page.route(f"**/models/{model_id}", with_transfer)
    sign_in(page, server, hash_="#models")
    page.wait_for_selector("#transfer-table tbody tr")
    protocols = page.eval_on_selector_all(
        "#transfer-table tbody tr", "rs => rs.map(r => r.dataset.protocol)"
    )
    assert protocols == [*transfer.PROTOCOLS, "probe"]
    row = page.locator("#transfer-table tr[data-protocol=as_rendered] td")
    assert row.nth(0).inner_text() == f"{measured['ours']['as_rendered']['recall@1'] * 100:.1f}%"
    verdict = measured["comparisons"]["random_init"]["as_rendered"]["recall@1"]["verdict"]
    assert (
        row.nth(4).get_attribute("data-verdict") == verdict and verdict in row.nth(4).inner_text()
    )

    shown["transfer"] = transfer.unavailable(transfer.UNSET)
    page.reload()
    page.wait_for_selector("#transfer-none")
    assert "CURIOSITY_TRANSFER_SET is not set" in page.inner_text("#transfer-none")


def test_the_model_card_says_its_data_figures_and_limits_and_downloads(page, server, api, model_id):
    card = api.get(f"/models/{model_id}/card", headers=AUTH)
    assert card.status_code == 200 and card.headers["content-type"].startswith("text/markdown")
    model = api.get(f"/models/{model_id}", headers=AUTH).json()
    text = card.text
    assert text.startswith(f"# Model card: ours (`{model_id}`)")
    for sentence in model["metrics"][
        "verdicts"
    ].values():  # every baseline's verdict, intervals and all
        assert f"- {sentence}" in text
    assert model["provenance"]["dataset_fingerprint"] in text
    assert f"curiosity export --snapshot {model['job_id']}" in text and "## Known limits" in text
    assert api.get("/models/nothing/card", headers=AUTH).status_code == 404

    sign_in(page, server, hash_="#models")
    page.wait_for_selector(f"#model-detail[data-model-id='{model_id}']:not([hidden])")
    page.wait_for_function("document.querySelector('#model-card').textContent.length > 0")
    assert page.text_content("#model-card") == text
    link = page.locator("#model-card-download")
    assert (
        link.get_attribute("href").startswith("blob:")
        and link.get_attribute("download") == f"model-card-{model_id}.md"
    )
