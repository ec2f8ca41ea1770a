"""Training jobs end to end: a real `curiosity serve` with its worker process, on the embedded
broker and on this machine's Redis; a worker killed mid-job; cancel; duplicate deliveries."""

import os
import signal
import uuid

import httpx
import psutil
import pytest

from tests.support import AUTH, Server, record, rest_post, wait_job

TINY = {
    "preset": "tiny",
    "stage1_iters": 3,
    "stage2_cycles": 2,
    "batch_size": 4,
    "grasp_distill_steps": 2,
}
FAST_LEASE = {
    "CURIOSITY_JOB_HEARTBEAT_S": "0.5",
    "CURIOSITY_JOB_LEASE_S": "4",
    "CURIOSITY_REAPER_INTERVAL_S": "1",
}


def seed_records(client: httpx.Client, n: int = 24, eval_objects: int = 4) -> None:
    for k in range(n):
        rec, images = record(["grasp", "push", "poke", "views"][k % 4], seed=k)
        assert rest_post(client, rec, images).status_code == 201
    for k in range(eval_objects):
        rec, images = record("views", seed=500 + k)
        rec["object_id"], rec["meta"] = f"eval-{k}", {"split": "eval", "category": "ab"[k % 2]}
        assert rest_post(client, rec, images).status_code == 201


def worker_pids(server: Server) -> list[int]:
    return [
        p.pid
        for p in psutil.Process(server.proc.pid).children(recursive=True)
        if "worker" in " ".join(p.cmdline())
    ]


@pytest.fixture(params=["embedded", "redis"])
def served(request, tmp_path):
    env = dict(FAST_LEASE)
    if request.param == "redis":
        env |= {
            "CURIOSITY_BROKER_URL": "redis://127.0.0.1:6379/0",
            "CURIOSITY_WORKER_QUEUE": f"test-{uuid.uuid4().hex[:10]}",
        }
    srv = Server(tmp_path, env).start()
    with srv.client() as client:
        seed_records(client)
        yield srv, client
    srv.stop()


def test_train_job_end_to_end(served, request):
    srv, client = served
    r = client.post("/jobs/train", json=TINY, headers=AUTH)
    assert r.status_code == 202
    job = wait_job(client, r.json()["job_id"])
    assert job["status"] == "succeeded", job["error"]
    assert job["progress"] == 1.0 and set(job["losses"]) == {
        "grasp",
        "push",
        "poke",
        "identity",
        "distill",
    }
    assert job["snapshot"]["counts"] == {
        "grasp": 6,
        "push": 6,
        "poke": 6,
        "views": 6,
    }  # the eval split is not in it
    assert job["model_id"]

    events = client.get(f"/jobs/{job['id']}/events", headers=AUTH, timeout=30).text
    assert (
        "event: progress" in events and '"losses"' in events and '"status": "succeeded"' in events
    )
    config = client.get(f"/models/{job['model_id']}", headers=AUTH).json()["config"]
    assert (
        config["preset"],
        config["grasp_angles"],
        config["grasp_symmetric"],
        config["head_only"],
    ) == ("tiny", "turned", True, ["poke"])  # the cpu preset's recipe

    if request.node.callspec.params["served"] != "embedded":
        return  # the broker carries a job's body as it is: one broker shows what follows
    # what a job asks for is what trains: the paper's 18-bin head asked once,
    # every task into the root
    r = client.post(
        "/jobs/train",
        json={**TINY, "grasp_angles": "bins", "grasp_symmetric": False, "head_only": []},
        headers=AUTH,
    )
    job = wait_job(client, r.json()["job_id"])
    config = client.get(f"/models/{job['model_id']}", headers=AUTH).json()["config"]
    assert (config["grasp_angles"], config["grasp_symmetric"], config["head_only"]) == (
        "bins",
        False,
        [],
    )


def test_bad_configs_are_422_naming_the_field(tmp_path):
    srv = Server(tmp_path, {"CURIOSITY_START_WORKER": "false"}).start()
    try:
        with srv.client() as client:
            for k in range(2):
                rec, images = record("grasp", seed=k)
                rest_post(client, rec, images)
            cases = [
                ({"tasks": ["grasp", "lick"]}, "tasks"),
                ({"stage1_iters": -1}, "stage1_iters"),
                ({"preset": "huge"}, "preset"),
                ({"tasks": ["push"]}, "push"),
                ({"colour": 1}, "colour"),
                ({"batch_size": 0}, "batch_size"),
                ({"tasks": []}, "tasks"),
                ({"workers": 9}, "workers"),
                ({"workers": 0}, "workers"),
                ({"workers": "2"}, "workers"),
            ]
            for body, word in cases:
                r = client.post("/jobs/train", json=body, headers=AUTH)
                assert r.status_code == 422 and word in r.json()["detail"], (body, r.text)
            assert client.get("/jobs", headers=AUTH).json()["items"] == []
            ingest_only = {"Authorization": "Bearer nope"}
            assert client.post("/jobs/train", json={}, headers=ingest_only).status_code == 401
            assert client.get("/jobs/nope", headers=AUTH).status_code == 404
    finally:
        srv.stop()


def test_cancel_before_start_and_mid_run(tmp_path):
    srv = Server(tmp_path, {**FAST_LEASE, "CURIOSITY_START_WORKER": "false"}).start()
    try:
        with srv.client() as client:
            seed_records(client, eval_objects=0)
            queued = client.post("/jobs/train", json=TINY, headers=AUTH).json()["job_id"]
            assert (
                client.post(f"/jobs/{queued}/cancel", headers=AUTH).json()["status"] == "canceled"
            )
            assert client.post(f"/jobs/{queued}/cancel", headers=AUTH).status_code == 409
    finally:
        srv.stop()
    # now with a worker: the canceled job is never run, a long one stops when asked
    srv = Server(tmp_path, FAST_LEASE, port=srv.port, grpc_port=srv.grpc_port).start()
    try:
        with srv.client() as client:
            long = client.post(
                "/jobs/train", json={"stage1_iters": 100_000, "batch_size": 4}, headers=AUTH
            ).json()
            wait_job(
                client, long["job_id"], lambda j: j["status"] == "running" and j["progress"] > 0
            )
            client.post(f"/jobs/{long['job_id']}/cancel", headers=AUTH)
            job = wait_job(client, long["job_id"], timeout=60)
            assert job["status"] == "canceled" and job["model_id"] is None
            assert client.get(f"/jobs/{queued}", headers=AUTH).json()["attempts"] == 0
    finally:
        srv.stop()


def test_killed_worker_resumes_from_its_checkpoint_and_finishes_once(tmp_path):
    srv = Server(tmp_path, FAST_LEASE).start()
    try:
        with srv.client() as client:
            seed_records(client)
            body = {
                "stage1_iters": 40,
                "stage2_cycles": 16,
                "batch_size": 4,
                "checkpoint_every": 5,
                "grasp_distill_steps": 2,
                "evaluate": False,
            }
            job_id = client.post("/jobs/train", json=body, headers=AUTH).json()["job_id"]
            job = wait_job(
                client, job_id, lambda j: j["status"] == "running" and j["progress"] > 0.15
            )
            assert job["status"] == "running"
            for pid in worker_pids(srv):
                os.kill(pid, signal.SIGKILL)
            job = wait_job(client, job_id)
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
            events = client.get(f"/jobs/{job_id}/events", headers=AUTH, timeout=30).text
            assert "worker lost" in events and "resuming from the last checkpoint" in events
            assert events.count('"status": "succeeded"') == 1
    finally:
        srv.stop()


def test_a_duplicate_delivery_runs_nothing(tmp_path, monkeypatch):
    srv = Server(tmp_path, {"CURIOSITY_START_WORKER": "false"}).start()
    try:
        with srv.client() as client:
            seed_records(client, eval_objects=0)
            job_id = client.post(
                "/jobs/train", json=TINY | {"evaluate": False}, headers=AUTH
            ).json()["job_id"]
        monkeypatch.setenv("CURIOSITY_DATA_DIR", str(tmp_path))
        from curiosity.service.config import get_settings
        from curiosity.workers import runner

        get_settings.cache_clear()
        runner._parts.cache_clear()
        assert runner.run_job(job_id) == "succeeded"
        assert runner.run_job(job_id) == "skipped"  # the broker delivered it again
        with srv.client() as client:
            job = client.get(f"/jobs/{job_id}", headers=AUTH).json()
        assert job["attempts"] == 1 and job["status"] == "succeeded"
    finally:
        get_settings.cache_clear()
        runner._parts.cache_clear()
        srv.stop()
