"""Which key scope may call which route: the whole matrix, on the REST app in this process
(TestClient, a SQLite database in a temporary folder, no worker). A route that is added without a
line here fails the first test, so every route's scopes are decided, not inherited by accident."""

import pytest
from fastapi.testclient import TestClient

from curiosity.service.api.app import create_app
from curiosity.service.config import Settings
from tests.support import ADMIN_KEY

ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}
OPEN = {
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("GET", "/problems"),
    ("GET", "/problems/{slug}"),
}
# the scopes (besides admin, which may call everything) that may call each route
MAY = {
    ("POST", "/interactions"): {"ingest"},
    ("GET", "/interactions"): {"ingest"},
    ("GET", "/interactions/{interaction_id}"): {"ingest"},
    ("DELETE", "/interactions/{interaction_id}"): set(),
    ("POST", "/interactions/{interaction_id}/quarantine"): set(),
    ("GET", "/blobs/{sha256}"): {"ingest"},
    ("GET", "/stats"): {"ingest"},
    ("POST", "/jobs/train"): {"train"},
    ("POST", "/jobs/study"): {"train"},
    ("GET", "/studies/{study_id}"): {"train"},
    ("GET", "/studies/{study_id}/table"): {"train"},
    ("POST", "/jobs/loop"): {"train"},
    ("POST", "/jobs/evaluate"): {"train"},
    ("GET", "/jobs"): {"train"},
    ("GET", "/jobs/{job_id}"): {"train"},
    ("POST", "/jobs/{job_id}/cancel"): {"train"},
    ("GET", "/jobs/{job_id}/events"): {"train"},
    ("GET", "/models"): {"infer", "train"},
    ("GET", "/models/{model_id}"): {"infer", "train"},
    ("GET", "/models/{model_id}/artifacts/{name}"): {"infer", "train"},
    ("POST", "/models/{model_id}/promote"): {"train"},
    ("GET", "/models/{model_id}/analysis"): {"infer", "train"},
    ("POST", "/models/{model_id}/analysis"): {"train"},
    ("GET", "/models/{model_id}/card"): {"infer", "train"},
    ("POST", "/exports"): {"train"},
    ("GET", "/exports/{job_id}"): {"train"},
    ("GET", "/exports/{job_id}/files/{name}"): {"train"},
    ("POST", "/embed"): {"infer"},
    ("POST", "/retrieve"): {"infer"},
    ("POST", "/graspmap"): {"infer"},
    ("GET", "/keys"): set(),
    ("POST", "/keys"): set(),
    ("DELETE", "/keys/{key_id}"): set(),
}
SCOPES = ("ingest", "infer", "train")


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("scopes"),
        admin_key=ADMIN_KEY,
        ingest_processes=0,
        start_worker=False,
    )
    app = create_app(settings)
    with TestClient(app) as c:
        c.keys = {}
        for scope in SCOPES:
            r = c.post("/keys", json={"scopes": [scope], "name": f"only {scope}"}, headers=ADMIN)
            assert r.status_code == 201, r.text
            c.keys[scope] = {"Authorization": f"Bearer {r.json()['secret']}"}
        yield c
    app.state.store.close()
    app.state.db.dispose()


def routes(client) -> set[tuple[str, str]]:
    return {
        (method.upper(), path)
        for path, ops in client.app.openapi()["paths"].items()
        for method in ops
    }


def call(client, method: str, path: str, headers: dict | None):
    url = path.replace("{sha256}", "0" * 64)
    for name in ("interaction_id", "study_id", "job_id", "model_id", "key_id", "name"):
        url = url.replace(
            "{" + name + "}",
            "00000000-0000-0000-0000-000000000000" if name != "name" else "embed.onnx",
        )
    return client.request(method, url, headers=headers or {})


def test_every_route_has_its_scopes_decided(client):
    assert routes(client) == set(MAY) | OPEN


@pytest.mark.parametrize("route", sorted(MAY), ids=lambda r: f"{r[0]} {r[1]}")
def test_a_key_passes_only_with_a_scope_the_route_takes(client, route):
    method, path = route
    assert call(client, method, path, None).status_code == 401
    for scope in SCOPES:
        r = call(client, method, path, client.keys[scope])
        if scope in MAY[route]:
            assert r.status_code not in (401, 403), (scope, r.status_code, r.text)
        else:
            assert (
                r.status_code == 403
                and repr(sorted(MAY[route] or {"admin"})[0]) in r.json()["detail"]
            ), (scope, r.text)
    assert call(client, method, path, ADMIN).status_code not in (401, 403)
