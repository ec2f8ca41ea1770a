"""A loop job on a real `curiosity serve` with its worker: its worker killed in the middle of a
round, the job goes on at that round, and nothing of the rounds before is done twice."""

import os
import signal
import sqlite3

import pytest

from curiosity.cli.loop import SMALL
from curiosity.cli.polling import ended
from tests.service.jobs.test_jobs import FAST_LEASE, worker_pids
from tests.support import AUTH, Server, wait_job


@pytest.mark.timeout(400)
def test_a_loop_whose_worker_is_killed_mid_round_goes_on_at_that_round(tmp_path):
    srv = Server(tmp_path, FAST_LEASE).start()
    try:
        with srv.client() as client:
            r = client.post("/jobs/loop", json=SMALL | {"name": "killed"}, headers=AUTH)
            assert r.status_code == 202, r.text
            job_id = r.json()["job_id"]
            job = wait_job(
                client,
                job_id,
                lambda j: ended(j) or j["phase"].startswith("round 1 (rounds 0 to 1): training"),
                timeout=300,
            )
            assert job["status"] == "running", job
            for pid in worker_pids(srv):  # while round 1's training job runs in it
                os.kill(pid, signal.SIGKILL)
            job = wait_job(client, job_id, timeout=300)
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
            first, second = job["result"]["rounds"]
            assert second["init_from_model"] == first["model_id"]
            events = client.get(f"/jobs/{job_id}/events", headers=AUTH, timeout=30).text
            assert events.count("event: round") == 2  # round 0 once, though the job ran twice
            train = client.get(f"/jobs/{second['train_job_id']}", headers=AUTH).json()
            assert train["status"] == "succeeded" and train["config"]["loop_id"] == job_id
            served = client.get("/models", headers=AUTH).json()["promoted"]
            assert served == second["served"]
        db = sqlite3.connect(tmp_path / "curiosity.db")
        kinds = dict(db.execute("SELECT kind, count(*) FROM jobs GROUP BY kind").fetchall())
        assert (
            kinds["train"] == 2 and kinds["loop"] == 1
        )  # round 1's training job resumed, not made again
        grasps = db.execute("SELECT count(*) FROM interactions WHERE kind = 'grasp'").fetchone()[0]
        assert (
            grasps == 24
        )  # round 1's grasps collected again after the kill: duplicates, not new records
    finally:
        srv.stop()
