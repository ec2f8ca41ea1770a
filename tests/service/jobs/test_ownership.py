"""Who may start, see, watch and cancel which job, and what counts toward a key's queue limit: the
matrix of two train keys, an admin and an infer key, on the REST app in this process (TestClient,
a SQLite database and the embedded broker in a temporary folder; no worker, so jobs stay queued)."""

import uuid

import pytest
from fastapi.testclient import TestClient

from curiosity.service.api.app import create_app
from curiosity.service.config import Settings
from curiosity.service.storage.tables import TrainedModel
from tests.support import ADMIN_KEY, multipart, record

LIMIT = 3  # jobs a key may have queued or running
ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}
TINY = {"tasks": ["grasp"], "stage1_iters": 1, "stage2_cycles": 1, "grasp_distill_steps": 1}
STUDY = {"variants": ["identity_only"], "seeds": [0], "stage2_cycles": 1}  # one job


@pytest.fixture
def app(tmp_path):
    settings = Settings(
        data_dir=tmp_path,
        admin_key=ADMIN_KEY,
        ingest_processes=0,
        start_worker=False,
        max_queued_jobs_per_key=LIMIT,
    )
    app = create_app(settings)
    with TestClient(app) as client:
        for kind, seed in [
            ("grasp", 1),
            ("views", 2),
        ]:  # what the training routes need to accept a job
            assert (
                client.post(
                    "/interactions", files=multipart(*record(kind, seed=seed)), headers=ADMIN
                ).status_code
                == 201
            )
        with (
            app.state.db.session() as session
        ):  # a trained model as a worker leaves it (its files are not read here)
            session.add(
                TrainedModel(
                    id=str(uuid.uuid4()),
                    preset="cpu",
                    config={},
                    artifacts={"embed.onnx": "0" * 64, "grasp.onnx": "1" * 64},
                )
            )
            session.commit()
        yield client
    app.state.store.close()
    app.state.db.dispose()


def key(client: TestClient, scope: str) -> dict:
    r = client.post("/keys", json={"scopes": [scope], "name": f"a {scope} key"}, headers=ADMIN)
    assert r.status_code == 201, r.text
    return {"Authorization": f"Bearer {r.json()['secret']}"}


def model_id(client: TestClient) -> str:
    return client.get("/models", headers=ADMIN).json()["items"][0]["id"]


def listed(client: TestClient, who: dict) -> set[str]:
    return {
        j["id"] for j in client.get("/jobs", params={"limit": 500}, headers=who).json()["items"]
    }


def assert_over_the_limit(r) -> None:
    assert r.status_code == 429, r.text
    assert (
        f"the limit is {LIMIT} jobs a key" in r.json()["detail"]
        and int(r.headers["retry-after"]) > 0
    )


def test_every_route_that_starts_a_job_counts_toward_the_keys_limit(app):
    """Analysis, evaluation, training, a study and promotion's index job are one key's jobs: past
    the limit each is 429 naming it (a promotion refused so is not made); another key's room is
    its own."""
    a, b = key(app, "train"), key(app, "train")
    model = model_id(app)
    started = [app.post(f"/models/{model}/analysis", headers=a) for _ in range(LIMIT)]
    assert [r.status_code for r in started] == [202] * LIMIT
    assert_over_the_limit(app.post(f"/models/{model}/analysis", headers=a))
    assert_over_the_limit(app.post("/jobs/evaluate", json={"model_id": model}, headers=a))
    assert_over_the_limit(app.post("/jobs/train", json=TINY, headers=a))
    assert_over_the_limit(app.post("/jobs/study", json=STUDY, headers=a))
    assert_over_the_limit(app.post(f"/models/{model}/promote", headers=a))
    assert (
        app.get("/models", headers=a).json()["promoted"] is None
    )  # the promotion went with its index job
    assert listed(app, ADMIN) == {r.json()["job_id"] for r in started}  # nothing else was created

    assert app.post(f"/models/{model}/analysis", headers=b).status_code == 202  # b's room is b's
    assert (
        app.post(f"/jobs/{started[0].json()['job_id']}/cancel", headers=a).json()["status"]
        == "canceled"
    )
    promoted = app.post(
        f"/models/{model}/promote", headers=a
    )  # room again: promoted, its index job a's
    assert promoted.status_code == 200 and app.get("/models", headers=a).json()["promoted"] == model
    assert promoted.json()["index_job_id"] in listed(app, a)
    assert_over_the_limit(app.post("/jobs/train", json=TINY, headers=a))


def test_a_key_sees_watches_and_cancels_only_its_own_jobs(app):
    a, b, infer = key(app, "train"), key(app, "train"), key(app, "infer")
    model = model_id(app)
    job_a = app.post("/jobs/train", json=TINY, headers=a).json()["job_id"]
    job_b = app.post(f"/models/{model}/analysis", headers=b).json()["job_id"]
    study = app.post("/jobs/study", json=STUDY, headers=b).json()
    (study_job,) = study["jobs"].values()
    job_admin = app.post("/jobs/evaluate", json={"model_id": model}, headers=ADMIN).json()["job_id"]

    assert listed(app, a) == {job_a} and listed(app, b) == {job_b, study_job}
    assert listed(app, ADMIN) == {job_a, job_b, study_job, job_admin}
    assert (
        app.get("/jobs", params={"status": "queued"}, headers=a).json()["items"][0]["id"] == job_a
    )

    nowhere = str(uuid.uuid4())
    for other in (job_b, study_job, job_admin, nowhere):  # another key's job reads as no job at all
        for r in (
            app.get(f"/jobs/{other}", headers=a),
            app.get(f"/jobs/{other}/events", headers=a),
            app.post(f"/jobs/{other}/cancel", headers=a),
        ):
            assert r.status_code == 404 and r.json()["detail"] == f"no job with id {other}", r.text
    for r in (
        app.get(f"/studies/{study['study_id']}", headers=a),
        app.get(f"/studies/{study['study_id']}/table", headers=a),
    ):
        assert r.status_code == 404 and "no study" in r.json()["detail"]
    assert app.get(f"/studies/{study['study_id']}", headers=b).status_code == 200
    assert app.get(f"/studies/{study['study_id']}", headers=ADMIN).status_code == 200
    assert (
        app.get(f"/jobs/{job_b}", headers=ADMIN).json()["status"] == "queued"
    )  # a's cancel did nothing

    assert app.get(f"/jobs/{job_a}", headers=a).json()["id"] == job_a
    assert app.post(f"/jobs/{job_b}/cancel", headers=b).json()["status"] == "canceled"
    assert (
        app.post(f"/jobs/{job_a}/cancel", headers=ADMIN).json()["status"] == "canceled"
    )  # an admin's reach is all

    # an infer key has no jobs, starts none, promotes nothing; models are shared: it and
    # every train key read them
    for r in (
        app.get("/jobs", headers=infer),
        app.get(f"/jobs/{job_a}", headers=infer),
        app.post(f"/models/{model}/analysis", headers=infer),
        app.post(f"/models/{model}/promote", headers=infer),
    ):
        assert r.status_code == 403, r.text
    for who in (a, b, infer):
        assert app.get("/models", headers=who).json()["items"][0]["id"] == model
        assert app.get(f"/models/{model}", headers=who).status_code == 200
        assert app.get(f"/models/{model}/analysis", headers=who).json()["status"] in (
            "running",
            "missing",
        )
