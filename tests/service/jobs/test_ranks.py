"""Data-parallel training jobs (`workers: 2`) on two worker processes of one `curiosity serve`: a
rank killed mid-job, on SQLite and on PostgreSQL, and a second rank that never comes."""

import os
import signal
import sqlite3
import subprocess
import sys

import psycopg
import pytest

from tests.service.jobs.test_jobs import FAST_LEASE, seed_records, worker_pids
from tests.support import AUTH, Server, wait_job

# Two ranks on two worker processes of `curiosity serve`, sized to take seconds: one torch thread
# a rank (2 ranks on 2 cores), batches of 2, checkpoints every 2 steps; the kill comes once a
# checkpoint is stored (progress >= 0.25 of 16 steps), with over half the steps still to run.
RANKS = FAST_LEASE | {
    "CURIOSITY_LOCAL_WORKERS": "2",
    "CURIOSITY_RANK_ADDRESS": "127.0.0.1",
    "CURIOSITY_LOADER_WORKERS": "0",
    "CURIOSITY_TRAIN_THREADS": "1",
    "CURIOSITY_RANK_WAIT_S": "60",
}
TWO_RANKS = {
    "stage1_iters": 12,
    "stage2_cycles": 4,
    "batch_size": 2,
    "checkpoint_every": 2,
    "evaluate": False,
    "grasp_distill_steps": 2,
    "workers": 2,
}


def rank_pids(srv: Server, job_id: str, database_url: str | None) -> dict[int, int]:
    """The pid of the worker process holding each rank (workers are named host:pid:tag): rank 0
    holds the job row, the others their job_ranks rows."""
    query = (
        "SELECT 0, worker FROM jobs WHERE id = {p} UNION ALL "
        "SELECT rank, worker FROM job_ranks WHERE job_id = {p} AND status = 'running'"
    )
    if database_url is None:
        with sqlite3.connect(srv.data_dir / "curiosity.db") as db:
            rows = db.execute(query.format(p="?"), (job_id, job_id)).fetchall()
    else:
        with psycopg.connect(database_url) as db:
            rows = db.execute(query.format(p="%s"), (job_id, job_id)).fetchall()
    return {rank: int(worker.split(":")[1]) for rank, worker in rows}


# each way a rank is lost once, each on one database: rank 0's (the reaper re-queues the job on its
# stale heartbeat, as it does on PostgreSQL in tests/workers/test_faults.py) on SQLite, rank 1's
# (rank 0 gives the job back) on PostgreSQL
@pytest.mark.parametrize(
    "backend, killed",
    [("sqlite", 0), ("postgres", 1)],
    ids=["sqlite-rank0", "postgres-rank1"],
)
def test_a_two_rank_job_survives_a_killed_rank_and_records_one_model(
    tmp_path, request, backend, killed
):
    """workers: 2 over two worker processes (`curiosity serve` with CURIOSITY_LOCAL_WORKERS=2):
    kill -9 the worker holding one rank mid-job. Rank 1 killed: rank 0 sees its peer gone and
    gives the job back at once. Rank 0 killed: rank 1 sees its peer gone and stops; the reaper
    finds rank 0's heartbeat stale and re-queues the job for both ranks. Either way serve starts a
    worker again, both ranks join again and resume from the last checkpoint; one model row, one
    success."""
    database_url = request.getfixturevalue("pg_database") if backend == "postgres" else None
    if database_url:  # migrated as in production (serve migrates SQLite alone)
        subprocess.run(
            [sys.executable, "-m", "curiosity.cli", "db", "upgrade"],
            check=True,
            capture_output=True,
            env={**os.environ, "CURIOSITY_DATABASE_URL": database_url},
        )
    srv = Server(
        tmp_path, RANKS | ({"CURIOSITY_DATABASE_URL": database_url} if database_url else {})
    ).start()
    try:
        with srv.client() as client:
            seed_records(client)
            job_id = client.post("/jobs/train", json=TWO_RANKS, headers=AUTH).json()["job_id"]
            job = wait_job(
                client, job_id, lambda j: j["status"] == "running" and j["progress"] >= 0.25
            )
            assert job["config"]["workers"] == 2 and job["progress"] < 0.6, job
            pids = rank_pids(srv, job_id, database_url)
            assert sorted(pids) == [0, 1] and set(pids.values()) == set(
                worker_pids(srv)
            )  # one rank a worker
            os.kill(pids[killed], signal.SIGKILL)
            job = wait_job(client, job_id, timeout=120)
            events = client.get(f"/jobs/{job_id}/events", headers=AUTH, timeout=30).text
            assert job["status"] == "succeeded" and job["attempts"] == 2, events[-3000:]
            # who gave the job back: rank 0 at once, or the reaper on rank 0's stale heartbeat
            assert ("a rank was lost" if killed == 1 else '"reason": "worker lost"') in events, (
                events[-3000:]
            )
            assert "resuming from the last checkpoint" in events
            assert events.count("rank 1 joined") == 2 and events.count('"status": "succeeded"') == 1
            models = client.get("/models", headers=AUTH).json()["items"]
            assert [m["id"] for m in models if m["job_id"] == job_id] == [job["model_id"]]
    finally:
        srv.stop()


def test_a_two_rank_job_fails_saying_why_when_its_second_rank_never_comes(tmp_path):
    """workers: 2 with one worker process: rank 0 waits CURIOSITY_RANK_WAIT_S for rank 1 (whose
    message waits behind it in the queue), then the job fails saying what it needs; the second
    delivery, when the worker is free, finds nothing to do."""
    srv = Server(
        tmp_path,
        FAST_LEASE
        | {
            "CURIOSITY_RANK_WAIT_S": "3",
            "CURIOSITY_TRAIN_THREADS": "1",
            "CURIOSITY_RANK_ADDRESS": "127.0.0.1",
        },
    ).start()
    try:
        with srv.client() as client:
            seed_records(client, eval_objects=0)
            job_id = client.post("/jobs/train", json=TWO_RANKS, headers=AUTH).json()["job_id"]
            job = wait_job(client, job_id, timeout=120)
            assert job["status"] == "failed" and job["attempts"] == 1, job
            assert (
                "not all 2 ranks joined within 3 s" in job["error"]
                and "2 worker processes" in job["error"]
            ), job
            assert (
                "rank 1 joined"
                not in client.get(f"/jobs/{job_id}/events", headers=AUTH, timeout=30).text
            )
        # the worker, free again, takes rank 1's message and skips it: the job
        # stays failed, tried once
        from curiosity.cli.polling import wait_until

        wait_until(
            srv.log_path.read_text,
            lambda log: "has no free rank: nothing to do" in log,
            timeout=60,
            interval=0.3,
        )
        with srv.client() as client:
            job = client.get(f"/jobs/{job_id}", headers=AUTH).json()
            assert job["status"] == "failed" and job["attempts"] == 1, job
    finally:
        srv.stop()
