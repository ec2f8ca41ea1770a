"""A worker killed (SIGKILL) while it writes a checkpoint, and again while it writes the exported
ONNX files: the job resumes from its last whole checkpoint, ends with exactly one model row, and
no partial file is ever stored under a key, listed, promoted or served. On SQLite + a blob folder
and on PostgreSQL + S3.

The server runs without a worker; the test runs each attempt of the job itself, as a worker runs
it (`curiosity.workers.runner.run_job`), in a process it starts with a hook: the hook lets the
chosen write begin (on a blob folder, half the bytes in the store's temporary file, as a write cut
short leaves them; S3 shows nothing of a PUT until it is whole), says so, and
waits to be killed there."""

import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from curiosity.cli.polling import wait_until
from curiosity.service.models import registry
from curiosity.service.storage.blobs import make_blob_store
from tests.support import (
    AUTH,
    NO_WORKER,
    Server,
    png,
    record,
    rest_post,
    settings_of,
    store_tiny_model,
    wait_for_file,
    wait_job,
)

# a lease of seconds, not minutes: long enough for a heartbeat to come through an export holding the
# interpreter on a loaded machine
FAST_LEASE = {
    "CURIOSITY_JOB_HEARTBEAT_S": "0.5",
    "CURIOSITY_JOB_LEASE_S": "8",
    "CURIOSITY_REAPER_INTERVAL_S": "0.5",
    "CURIOSITY_MODEL_REFRESH_S": "0.3",
    "CURIOSITY_LOADER_WORKERS": "0",
    "CURIOSITY_TRAIN_THREADS": "1",
}
# checkpoints after stage 1's steps 2 and 4 and stage 2's step 2; then embed.onnx, grasp.onnx
JOB = {
    "preset": "tiny",
    "tasks": ["grasp"],
    "stage1_iters": 4,
    "stage2_cycles": 2,
    "checkpoint_every": 2,
    "batch_size": 2,
    "evaluate": False,
    "grasp_angles": "bins",
    "grasp_symmetric": False,
}

# the worker, cut at the second write of one kind: "checkpoint" (torch.save's zip) or
# "model" (an ONNX file)
WORKER = """
import os, pathlib, sys, tempfile, time
from curiosity.workers import runner

job_id, cut, marker = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])
writes = {"checkpoint": 0, "model": 0}
put = runner.JobRun.put

def cut_short(self, blob):
    kind = "checkpoint" if blob[:4] == b"PK\\x03\\x04" else "model"
    writes[kind] += 1
    if kind == cut and writes[kind] == 2:
        # a blob folder writes a temporary file, then links it into place
        if hasattr(self.blobs, "tmp"):
            fd, _ = tempfile.mkstemp(dir=self.blobs.tmp)
            os.write(fd, blob[: len(blob) // 2])
            os.fsync(fd)
        marker.touch()
        time.sleep(3600)
    return put(self, blob)

runner.JobRun.put = cut_short
print(runner.run_job(job_id), flush=True)
"""


STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_worker_left():
    """A worker process that a failing test leaves running is killed."""
    yield
    for proc in STARTED:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    STARTED.clear()


def worker(env: dict, job_id: str, cut: str = "", marker=None) -> subprocess.Popen:
    """An attempt at the job, as a worker makes one, in a process of its own
    (cut at `cut`: WORKER)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, job_id, cut, str(marker or "")],
        env={**os.environ, **env},
        stdout=subprocess.PIPE,
        text=True,
    )
    STARTED.append(proc)
    return proc


def kill_at(env: dict, job_id: str, cut: str, tmp_path, client) -> None:
    """Run an attempt of the job until it is in the middle of the write `cut`, kill -9 it, and
    wait until the reaper has put the job back in the queue."""
    marker = tmp_path / f"at-{cut}"
    proc = worker(env, job_id, cut, marker)
    try:
        wait_for_file(marker, proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    job = wait_job(client, job_id, lambda j: j["status"] == "queued", timeout=60)
    assert job["model_id"] is None


@pytest.mark.timeout(600)
def test_a_worker_killed_writing_a_checkpoint_and_then_the_onnx_files_resumes_to_one_whole_model(
    tmp_path, backend_env
):
    env = FAST_LEASE | backend_env | {"CURIOSITY_DATA_DIR": str(tmp_path)}
    settings = settings_of(tmp_path, env)
    blobs = make_blob_store(settings)
    srv = Server(tmp_path, NO_WORKER | env).start()
    try:
        with srv.client() as client:
            for k in range(8):
                assert rest_post(client, *record("grasp", seed=k)).status_code == 201
            job_id = client.post("/jobs/train", json=JOB, headers=AUTH).json()["job_id"]
            model_id = registry.model_id_for_job(job_id)

            kill_at(env, job_id, "checkpoint", tmp_path, client)
            if hasattr(
                blobs, "tmp"
            ):  # the cut write's half is there, in the store's temporary folder only
                assert len(list(blobs.tmp.iterdir())) == 1
            kill_at(
                env, job_id, "model", tmp_path, client
            )  # embed.onnx stored whole, grasp.onnx half
            assert client.get(f"/models/{model_id}", headers=AUTH).status_code == 404
            assert client.post(f"/models/{model_id}/promote", headers=AUTH).status_code == 404

            last = worker(env, job_id)
            assert last.communicate(timeout=300)[0].strip() == "succeeded"
            job = client.get(f"/jobs/{job_id}", headers=AUTH).json()
            assert (
                job["status"] == "succeeded"
                and job["attempts"] == 3
                and job["model_id"] == model_id
            ), job
            events = client.get(f"/jobs/{job_id}/events", headers=AUTH, timeout=30).text
            assert (
                events.count("resuming from the last checkpoint") == 2
                and events.count('"status": "succeeded"') == 1
            )
            models = [
                m["id"]
                for m in client.get("/models", headers=AUTH).json()["items"]
                if m["job_id"] == job_id
            ]
            assert models == [model_id]

            # every stored blob is whole (get() checks its bytes against its key); the sweep takes
            # the halves the kills left and keeps what the model refers to; promoted, it is served
            for key in blobs.keys():
                blobs.get(key)
            if hasattr(
                blobs, "tmp"
            ):  # the halves as an hour later: a younger one may be a write in progress
                an_hour_ago = time.time() - 3600
                for path in blobs.tmp.iterdir():
                    os.utime(path, (an_hour_ago, an_hour_ago))
            subprocess.run(
                [sys.executable, "-m", "curiosity.cli", "blobs", "sweep", "--grace-s", "0"],
                check=True,
                capture_output=True,
                env={**os.environ, **env},
            )
            if hasattr(blobs, "tmp"):
                assert list(blobs.tmp.iterdir()) == []
            model = client.get(f"/models/{model_id}", headers=AUTH).json()
            assert blobs.missing(a["sha256"] for a in model["artifacts"].values()) == set()
            assert client.post(f"/models/{model_id}/promote", headers=AUTH).status_code == 200
            r = wait_until(
                lambda: client.post(
                    "/embed", files={"image": ("a.png", png(seed=1), "image/png")}, headers=AUTH
                ),
                lambda r: r.status_code != 503,
                timeout=30,
                interval=0.1,
            )
            assert r.status_code == 200 and r.json()["model_id"] == model_id, r.text
    finally:
        srv.stop()


def fill(folder) -> None:
    """Write a file in `folder` until its file system has no byte left."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        for size in (1 << 20, 4096, 1):
            try:
                while os.write(fd, b"\0" * size):
                    pass
            except OSError:  # full: on to smaller writes, for what a block left
                pass
    finally:
        os.close(fd)


QUERY = {"image": ("q.png", png(128, 128), "image/png")}  # a grasp patch (107 px) fits in it
# the cpu preset's network: a 56 MB checkpoint every 3 steps
LONG_JOB = JOB | {"preset": "cpu", "stage1_iters": 1000, "checkpoint_every": 3}


def serving(client, env: dict, settings) -> dict:
    """Records, a model promoted with its index, and what /retrieve answers with it."""
    for k in range(8):
        assert rest_post(client, *record("grasp", seed=k)).status_code == 201
    model_id = store_tiny_model(settings)
    index_job = client.post(f"/models/{model_id}/promote", headers=AUTH).json()["index_job_id"]
    assert worker(env, index_job).communicate(timeout=300)[0].strip() == "succeeded"
    answer = wait_until(
        lambda: client.post("/retrieve", files=QUERY, headers=AUTH),
        lambda r: r.status_code != 503,
        timeout=30,
        interval=0.1,
    )
    assert answer.status_code == 200, answer.text
    return answer.json()


def train_then_fill(client, env: dict, full) -> tuple[dict, str]:
    """A long training job, the disk `full` filled once its first checkpoint is stored (its fourth
    step reported), and filled again once the job's worker has ended (the write that failed gave
    its space back); the job then, and what its worker process said."""
    job_id = client.post("/jobs/train", json=LONG_JOB, headers=AUTH).json()["job_id"]
    training = worker(env, job_id)
    wait_job(client, job_id, lambda j: j["status"] == "running" and j["progress"] * 1002 >= 4)
    fill(full)
    said = training.communicate(timeout=300)[0]
    fill(full)
    return client.get(f"/jobs/{job_id}", headers=AUTH).json(), said


def failed_by_name(job: dict, folder, said: str) -> None:
    assert job["status"] == "failed" and job["error"].startswith("storage is full"), (job, said)
    assert str(folder) not in job["error"] and "Errno" not in job["error"]


def still_serving(client, retrieved: dict) -> None:
    """Ingest is 507 (named, no path); inference answers as before; /readyz
    says the disk is short."""
    r = rest_post(client, *record("grasp", seed=100))
    assert r.status_code == 507 and r.json()["detail"].startswith("storage is full"), r.text
    assert "/" not in r.json()["detail"]
    assert client.post("/retrieve", files=QUERY, headers=AUTH).json() == retrieved
    assert client.post("/embed", files=QUERY, headers=AUTH).status_code == 200
    assert client.post("/graspmap", files=QUERY, headers=AUTH).status_code == 200
    assert client.get("/readyz").json()["checks"]["disk"] != "ok"


def nothing_corrupt(blobs, database=None) -> None:
    """Every stored blob whole, no temporary file left behind, the SQLite file intact."""
    for key in blobs.keys():
        blobs.get(key)
    assert list(blobs.tmp.iterdir()) == []
    if database is not None:
        with sqlite3.connect(database) as db:
            assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)


@pytest.mark.timeout(600)
def test_a_blob_disk_that_fills_while_a_job_trains_fails_it_by_name_and_inference_goes_on(
    tmp_path, tmpfs
):
    """The blob folder on a 300 MB tmpfs (the database beside it, on a disk with room): the job's
    next checkpoint does not fit, and the job fails saying the disk is full."""
    full = tmpfs(300 << 20)
    env = FAST_LEASE | {
        "CURIOSITY_DATA_DIR": str(tmp_path),
        "CURIOSITY_BLOB_URL": f"file://{full}",
        "CURIOSITY_MIN_FREE_BYTES": str(1 << 20),
        "CURIOSITY_GALLERY_SETTLE_S": "0",
    }
    settings = settings_of(tmp_path, env)
    blobs = make_blob_store(settings)
    srv = Server(tmp_path, NO_WORKER | env).start()
    try:
        with srv.client() as client:
            retrieved = serving(client, env, settings)
            job, said = train_then_fill(client, env, full)
            failed_by_name(job, full, said)
            still_serving(client, retrieved)
            nothing_corrupt(blobs, tmp_path / "curiosity.db")
            (full / "filler").unlink()
            assert rest_post(client, *record("grasp", seed=101)).status_code == 201
            assert client.get("/readyz").status_code == 200
    finally:
        srv.stop()


@pytest.mark.timeout(600)
def test_a_data_disk_that_fills_while_a_job_trains_fails_it_by_name_or_holds_it_until_freed(
    tmp_path, tmpfs
):
    """The embedded default (SQLite, blobs, broker) on a 300 MB tmpfs. Whichever write meets the
    full disk first decides: a checkpoint's (its space given back), and the job fails by name; the
    database's, and its failure cannot be written either, so the job waits, its lease running
    out, until space is freed: the reaper re-queues it and the next worker resumes it from its
    last checkpoint (then it is canceled). Nothing corrupt either way."""
    data = tmpfs(300 << 20)
    env = FAST_LEASE | {
        "CURIOSITY_DATA_DIR": str(data),
        "CURIOSITY_MIN_FREE_BYTES": str(1 << 20),
        "CURIOSITY_GALLERY_SETTLE_S": "0",
    }
    settings = settings_of(data, env)
    blobs = make_blob_store(settings)
    srv = Server(data, NO_WORKER | env, log_name="../serve.log").start()
    try:
        with srv.client() as client:
            retrieved = serving(client, env, settings)
            job, said = train_then_fill(client, env, data)
            held = job["status"] == "running"  # its failure could not be written: it waits
            if not held:
                failed_by_name(job, data, said)
            still_serving(client, retrieved)
            nothing_corrupt(blobs, data / "curiosity.db")

            (data / "filler").unlink()
            assert rest_post(client, *record("grasp", seed=101)).status_code == 201
            if held:  # re-queued once the reaper can write, and resumed by the next worker
                wait_job(client, job["id"], lambda j: j["status"] == "queued", timeout=60)
                resumed = worker(env, job["id"])
                wait_job(
                    client, job["id"], lambda j: j["status"] == "running" and j["attempts"] == 2
                )
                assert client.post(f"/jobs/{job['id']}/cancel", headers=AUTH).status_code == 200
                assert resumed.communicate(timeout=120)[0].strip() == "canceled"
                events = client.get(
                    f"/jobs/{job['id']}/events", headers=AUTH, timeout=30
                ).text  # ended: it ends
                assert "resuming from the last checkpoint" in events
    finally:
        srv.stop()
