"""Browser tests of the dashboard: Debian's headless Chromium driven by Playwright (sync API)
against a real `curiosity serve` (with its worker) on loopback. Screenshots go to
test-artifacts/dashboard/."""

import re
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

# AUTH, wait_job: for the tests
from tests.support import ADMIN_KEY, AUTH, Server, record, rest_post, wait_job  # noqa: F401

ARTIFACTS = Path(__file__).resolve().parents[3] / "test-artifacts" / "dashboard"
# a promoted model is picked up within half a second (the default job heartbeat stays: no test
# here kills a worker)
SERVE_ENV = {"CURIOSITY_MODEL_REFRESH_S": "0.5"}
TINY = {
    "preset": "tiny",
    "stage1_iters": 3,
    "stage2_cycles": 3,
    "batch_size": 4,
    "grasp_distill_steps": 2,
}


def shape_png(n: int, view: int, size: int = 96) -> bytes:
    """A picture of object n from one viewpoint: a coloured shape on a table, so that thumbnails and
    crops show something a person can tell apart."""
    from curiosity.workers.data import synthetic

    obj = synthetic.make_objects(n + 1, np.random.default_rng(0))[n]
    rng = np.random.default_rng(1000 * n + view)
    img = synthetic.render(
        obj,
        size,
        (size / 2 + rng.uniform(-8, 8), size / 2 + rng.uniform(-8, 8)),
        float(rng.uniform(0, 180)),
        size / 4,
        rng,
    )
    return cv2.imencode(".png", img)[1].tobytes()


def seed_records(client: httpx.Client, n: int = 24, eval_objects: int = 4) -> dict:
    """A few records of each kind for training, and views of held-out objects (meta split=eval, two
    categories) so that evaluation runs. Answers the counts per kind."""
    counts = {"grasp": 0, "push": 0, "poke": 0, "views": 0}
    for k in range(n):
        kind = ["grasp", "push", "poke", "views"][k % 4]
        rec, images = record(kind, seed=k)
        if kind == "views":
            images = [("view", shape_png(k % 6, 10 * k + v)) for v in range(3)]
        elif kind == "push":
            images = [
                ("image_before", shape_png(k % 6, 50 + k)),
                ("image_after", shape_png(k % 6, 60 + k)),
            ]
        else:
            images = [("image", shape_png(k % 6, 50 + k))]
        assert rest_post(client, rec, images).status_code == 201
        counts[kind] += 1
    for k in range(eval_objects):
        rec, _ = record("views", seed=500 + k)
        rec["object_id"], rec["meta"] = f"eval-{k}", {"split": "eval", "category": "ab"[k % 2]}
        assert (
            rest_post(client, rec, [("view", shape_png(6 + k, v)) for v in range(3)]).status_code
            == 201
        )
        counts["views"] += 1
    return counts


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("dashboard"), SERVE_ENV).start()
    with srv.client() as client:
        srv.counts = seed_records(client)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def api(server):
    with server.client() as client:
        yield client


@pytest.fixture
def page(browser, server, request):
    """A fresh browser context (so a fresh sessionStorage) on the dashboard, with a screenshot of
    the last state saved whatever the outcome, and no uncaught page errors allowed."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    context = browser.new_context(viewport={"width": 1360, "height": 900})
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
    try:
        pg.screenshot(path=str(ARTIFACTS / f"{name}-final.png"), full_page=True)
    finally:
        context.close()
    assert not errors, f"uncaught errors in the page: {errors}"


def sign_in(pg, server, key: str = ADMIN_KEY, hash_: str = "") -> None:
    pg.goto(server.url + "/" + hash_)
    pg.fill("#key-input", key)
    pg.click("#login-form button[type=submit]")


def shot(pg, name: str) -> None:
    pg.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)
