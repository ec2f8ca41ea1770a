"""The jobs and models pages drawn from known answers, in a real browser: the dashboard's own files,
and an API that answers what a model row and a job's events hold (Playwright routes the requests;
no server, no training). What a person needs is checked where it is drawn: the loss chart's log
axis, legend and ticks; the recall bars' values and whiskers; the heads' units; a reasoned "—"."""

import json
from pathlib import Path

import pytest

from tests.service.dashboard.conftest import ARTIFACTS

DASHBOARD = Path(__file__).resolve().parents[3] / "service" / "dashboard"
ORIGIN = "http://curiosity.test"
TYPES = {
    ".html": "text/html",
    ".js": "text/javascript",
    ".css": "text/css",
    ".svg": "image/svg+xml",
}


def method(r1: float, half: float = 0.04, probe: float | None = 0.61) -> dict:
    values = {
        "recall@1": r1,
        "recall@5": min(1, r1 + 0.2),
        "recall@10": min(1, r1 + 0.3),
        "recall@20": min(1, r1 + 0.35),
        "mAP": r1 / 2,
    }
    levels = {"instance": values, "category": {k: v * 0.8 for k, v in values.items()}}
    intervals = {
        lv: {k: [max(0, v - half), min(1, v + half)] for k, v in vs.items()}
        for lv, vs in levels.items()
    }
    if probe is not None:
        intervals["linear_probe_accuracy"] = [probe - 0.05, probe + 0.05]
    return {
        **levels,
        "intervals": intervals,
        "linear_probe_accuracy": probe,
        "n_objects": 12,
        "n_queries": 36,
    }


METRICS = {
    "ours": method(0.4123456789, probe=None),
    "random_init": method(0.2, probe=0.5) | {"n_runs": 3},
    "colour_histogram": method(0.31, probe=0.55),
    "validation_heads": {
        "grasp_accuracy": 0.5833333,
        "grasp_majority_baseline": 0.5,
        "grasp_n": 12,
        "grasp_success_rate": 0.5,
        "grasp_balanced_accuracy": None,
        "grasp_auc": None,
        "push_mse_std": 0.987654321,
        "push_rmse": [0.0123456789, 0.04, 0.2, 0.003, 1.5],
        "poke_mse_std": 1.0234,
        "poke_rmse": [0.123456789, 42.123456],
    },
    "validation_retrieval": {"instance_recall@1": 0.3333333, "instance_mAP": 0.25},
}
MODEL = {
    "id": "m1-0000-0000",
    "name": "ours",
    "preset": "cpu",
    "created_at": "2026-01-02T03:04:05Z",
    "job_id": "j1-0000",
    "promoted": False,
    "promoted_at": None,
    "metrics": METRICS,
    "verification": {},
    "artifacts": {},
}
LOSSES = [
    (1, 0.1, {"grasp": 0.69}),
    (1, 0.3, {"grasp": 0.31}),
    (1, 0.5, {"grasp": 0.12}),
    (2, 0.7, {"grasp": 0.1, "push": 1.9, "identity": 0.25}),
    (2, 1.0, {"grasp": 0.08, "push": 0.7, "identity": 0.006}),
]
JOB = {
    "id": "j1-0000",
    "kind": "train",
    "status": "succeeded",
    "progress": 1.0,
    "losses": {"grasp": 0.080000001},
    "config": {"name": "ours", "evaluate": True},
    "created_at": "2026-01-02T03:04:05Z",
    "model_id": MODEL["id"],
    "error": None,
}


def events() -> str:
    out = [
        f"id: {n}\nevent: progress\ndata: "
        f"{json.dumps({'stage': s, 'step': n, 'steps': 5, 'progress': x, 'losses': ls})}\n\n"
        for n, (s, x, ls) in enumerate(LOSSES, 1)
    ]
    return "".join(out) + 'id: 9\nevent: status\ndata: {"status": "succeeded"}\n\n'


def answer(route):
    path = route.request.url[len(ORIGIN) :].split("?")[0]
    if path == "/" or path.startswith("/dashboard/"):
        name = "index.html" if path == "/" else path.rsplit("/", 1)[1]
        return route.fulfill(path=str(DASHBOARD / name), content_type=TYPES[Path(name).suffix])
    body = {
        "/models": {"items": [MODEL], "promoted": None},
        f"/models/{MODEL['id']}": MODEL,
        "/jobs": {"items": [JOB]},
        f"/jobs/{JOB['id']}": JOB,
        "/interactions": {"items": [], "next_cursor": None},
        "/stats": {"total": 0, "counts": {}, "robots": {}, "objects": {}, "blobs": 0},
    }.get(path)
    if path == f"/jobs/{JOB['id']}/events":
        return route.fulfill(status=200, content_type="text/event-stream", body=events())
    if body is None:
        return route.fulfill(
            status=404, content_type="application/problem+json", body='{"title": "Not Found"}'
        )
    return route.fulfill(status=200, content_type="application/json", body=json.dumps(body))


@pytest.fixture
def offline(browser):
    context = browser.new_context(viewport={"width": 1360, "height": 900})
    context.route(f"{ORIGIN}/**", answer)
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(ORIGIN + "/")
    pg.fill("#key-input", "a-key")
    pg.click("#login-form button[type=submit]")
    yield pg
    context.close()
    assert not errors, errors


def all_text(pg, selector: str) -> list[str]:
    return pg.eval_on_selector_all(selector, "ns => ns.map(n => n.textContent)")


def test_the_jobs_loss_chart_is_readable(offline):
    pg = offline
    pg.evaluate(f"location.hash = '#jobs/{JOB['id']}'")
    pg.wait_for_selector(".loss-chart polyline[data-task=identity]")
    pg.wait_for_selector("#job-detail-status.succeeded")
    pg.screenshot(path=str(ARTIFACTS / "figures-jobs.png"), full_page=True)
    svg = pg.locator(".loss-chart svg")
    assert (
        svg.is_visible() and svg.get_attribute("data-scale") == "log"
    )  # 0.006 to 1.9: more than two decades
    assert pg.text_content(".loss-chart .y-label") == "loss (log scale)"
    assert pg.text_content(".loss-chart .x-label").startswith("training progress")
    assert all_text(pg, ".loss-chart .y-tick") == ["0.001", "0.01", "0.1", "1", "10"]
    assert all_text(pg, ".loss-chart .x-tick") == ["0%", "25%", "50%", "75%", "100%"]
    assert all_text(pg, ".loss-chart .legend-entry text") == ["grasp", "push", "identity"]
    for task in ("grasp", "push", "identity"):
        line = pg.locator(f".loss-chart polyline[data-task={task}]")
        assert line.is_visible()
        assert int(line.get_attribute("data-points")) == sum(task in ls for _, _, ls in LOSSES)
        assert line.get_attribute("stroke") == pg.get_attribute(
            f".loss-chart .legend-entry[data-name={task}] line", "stroke"
        )
    assert "stage 2" in all_text(pg, ".loss-chart .mark-label")
    # the jobs table's latest losses to three significant figures, not 0.080000001
    assert "grasp 0.0800" in pg.inner_text(f"#jobs-table tr[data-job-id='{JOB['id']}']")


def test_the_models_page_bars_and_figures_are_readable(offline):
    pg = offline
    pg.evaluate(f"location.hash = '#models/{MODEL['id']}'")
    pg.wait_for_selector("#chart-instance svg")
    pg.wait_for_selector("#heads-table")
    pg.screenshot(path=str(ARTIFACTS / "figures-models.png"), full_page=True)
    for level in ("instance", "category"):
        chart = f"#chart-{level}"
        assert pg.locator(f"{chart} svg").is_visible()
        assert pg.text_content(f"{chart} .y-label") == f"{level} recall@k (%)"
        assert all_text(pg, f"{chart} .y-tick") == ["0%", "20%", "40%", "60%", "80%", "100%"]
        assert all_text(pg, f"{chart} .x-tick") == ["R@1", "R@5", "R@10", "R@20"]
        assert all_text(pg, f"{chart} .legend-entry text") == [
            "ours",
            "colour histogram",
            "random init",
        ]
        r1 = METRICS["ours"][level]["recall@1"]
        sel = "[data-series='ours'][data-group='R@1']"
        assert pg.text_content(f"{chart} text.value{sel}") == str(round(r1 * 100))
        whisker = pg.locator(f"{chart} path.errorbar{sel}")
        assert whisker.is_visible()
        interval = [float(whisker.get_attribute(a)) for a in ("data-low", "data-high")]
        assert interval == METRICS["ours"]["intervals"][level]["recall@1"]
        assert (
            pg.locator(f"{chart} text.value").count()
            == pg.locator(f"{chart} rect.bar").count()
            == 12
        )
        assert pg.locator(f"{chart} text.value").first.is_visible()
    # the table: percentages to one decimal, a missing probe a dash that says why
    ours = pg.locator("#metrics-table tr[data-method=ours] td")
    assert ours.nth(0).inner_text() == "41.2%"
    assert ours.nth(10).inner_text() == "—" and "no linear probe" in ours.nth(10).get_attribute(
        "title"
    )
    assert "no linear probe" in pg.get_attribute(
        f"#models-table tr[data-model-id='{MODEL['id']}'] td:nth-child(7)", "title"
    )
    # the heads: units, three significant figures, and reasons for what is missing
    cell = lambda key: pg.locator(f"#heads-table tr[data-figure='{key}'] td")  # noqa: E731
    assert (
        cell("push_rmse").inner_text()
        == "x start 12.3 mm, y start 40.0 mm, x final 200 mm, y final 3.00 mm, z height 1.50 m"
    )
    assert "robot frame" in cell("push_rmse").get_attribute("title")
    assert cell("poke_rmse").inner_text() == "slope 0.123, intercept 42.1"
    assert (
        cell("push_mse_std").inner_text() == "0.988"
        and cell("grasp_accuracy").inner_text() == "58.3%"
    )
    assert cell("grasp_n").inner_text() == "12"
    for key in ("grasp_balanced_accuracy", "grasp_auc"):
        assert cell(key).inner_text() == "—" and "same outcome" in cell(key).get_attribute("title")
    assert cell("validation_instance_recall@1").inner_text() == "33.3%"
    assert "0.123456789" not in pg.inner_text(
        "#model-detail"
    ) and "0.0123456789" not in pg.inner_text("#model-detail")
