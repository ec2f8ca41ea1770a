"""Where a training job is, as GET /jobs/{id}, the CLI and the dashboard say it: its phase, the step
of the stage it trains and the time left to its last step. No worker runs here: the test moves one
job along as a worker does (claim, progress events, heartbeats with progress, finish), so each
phase can be looked at for as long as it takes."""

import re
import time

import pytest

from curiosity.cli.watch import phase_text
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.storage.db import Database
from tests.service.dashboard.conftest import AUTH, seed_records, shot, sign_in
from tests.support import NO_WORKER, Server, settings_of

ENV = NO_WORKER | {"CURIOSITY_JOB_LEASE_S": "3600"}  # the test's heartbeats are the only ones


@pytest.fixture(scope="module")
def server(
    tmp_path_factory,
):  # this module's own: without a worker, nothing takes the job from the test
    srv = Server(tmp_path_factory.mktemp("progress"), ENV).start()
    with srv.client() as client:
        seed_records(client, n=8)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def db(server):
    database = Database(settings_of(server.data_dir, ENV | {"CURIOSITY_AUTO_MIGRATE": "false"}))
    yield database
    database.dispose()


def progress(db, job_id: str, stage: int, step: int, steps: int, share: float) -> None:
    with db.session() as session:
        jobs.add_event(
            session,
            job_id,
            "progress",
            {
                "stage": stage,
                "step": step,
                "steps": steps,
                "progress": share,
                "losses": {"grasp": 0.6},
            },
        )
        jobs.heartbeat(session, job_id, "test-worker", progress=share * 0.9)


def test_a_job_says_its_phase_and_time_left_through_the_api_the_cli_and_the_dashboard(
    server, api, db, page
):
    job_id = api.post(
        "/jobs/train", json={"stage1_iters": 100, "stage2_cycles": 5}, headers=AUTH
    ).json()["job_id"]
    read = lambda: api.get(f"/jobs/{job_id}", headers=AUTH).json()  # noqa: E731
    assert read()["phase"] == "queued" and read()["eta_s"] is None
    with db.session() as session:
        assert jobs.claim(session, job_id, "test-worker")
    assert read()["phase"] == "loading the data"

    progress(db, job_id, 1, 10, 100, 0.1)
    assert read()["phase"] == "stage 1" and read()["eta_s"] is None  # one point: no rate yet
    time.sleep(2.2)
    progress(db, job_id, 1, 30, 100, 0.3)
    job = read()
    assert job["phase"] == "stage 1" and job["step"] == [30, 100]
    # 0.2 of the steps in ~2.2 s: the 0.7 left take ~7.7 s
    assert 5 < job["eta_s"] < 9, job["eta_s"]
    assert re.fullmatch(
        r"stage 1 \(step 30 of 100, about \d s of training left\)", phase_text(job)
    ), phase_text(job)
    listed = next(j for j in api.get("/jobs", headers=AUTH).json()["items"] if j["id"] == job_id)
    assert listed["phase"] == "stage 1" and listed["step"] == [30, 100]

    sign_in(page, server, hash_=f"#jobs/{job_id}")
    stage = page.locator("#job-detail-stage")
    page.wait_for_function(
        "() => document.querySelector('#job-detail-stage').textContent"
        ".startsWith('stage 1 · step 30 of 100')"
    )
    assert re.fullmatch(
        r"stage 1 · step 30 of 100 · about \d+ s of training left", stage.inner_text()
    ), stage.inner_text()
    assert (
        page.locator(f"#jobs-table tr[data-job-id='{job_id}'] .job-phase")
        .inner_text()
        .startswith("stage 1")
    )

    progress(
        db, job_id, 2, 3, 5, 0.8
    )  # the dashboard follows the events: stage 2 as soon as it is reported
    page.wait_for_function(
        "() => document.querySelector('#job-detail-stage').textContent"
        ".startsWith('stage 2 · step 3 of 5')"
    )
    assert read()["phase"] == "stage 2" and read()["step"] == [3, 5]
    assert (
        read()["eta_s"] is None
    )  # one point of stage 2: its rate, not stage 1's, is not known yet

    # the steps are done and the job evaluates, then exports: the row's progress says which
    with db.session() as session:
        jobs.heartbeat(session, job_id, "test-worker", progress=0.9)
    assert read() | {"losses": None} == read() | {
        "phase": "evaluating on the held-out objects",
        "step": None,
        "eta_s": None,
        "losses": None,
    }
    page.wait_for_selector("#job-detail-stage[data-phase='evaluating on the held-out objects']")
    assert page.inner_text("#job-detail-stage") == "evaluating on the held-out objects"
    shot(page, "job-evaluating")
    with db.session() as session:
        jobs.heartbeat(session, job_id, "test-worker", progress=0.95)
    assert read()["phase"] == "exporting and verifying"
    page.wait_for_selector("#job-detail-stage[data-phase='exporting and verifying']")

    with db.session() as session:
        assert jobs.finish(session, job_id, "test-worker", jobs.FAILED, error="stopped by the test")
    job = read()
    assert job["phase"] == "failed" and phase_text(job) == ""
    page.wait_for_selector("#job-detail-stage[data-phase='failed']", state="attached")
    assert page.inner_text("#job-detail-stage") == ""
