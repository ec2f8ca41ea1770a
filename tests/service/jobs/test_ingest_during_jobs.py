"""A job must not stop ingest: on the embedded default (SQLite, one writer at a time) a training job
takes its snapshot in one short write transaction and reads its dataset in a read transaction, so
robots keep storing records while it loads. The same on PostgreSQL + S3, where nothing the job
holds may block a writer either (its dataset's images then come from S3)."""

import json
import threading
import time
from datetime import datetime

import numpy as np
import pytest

from tests.support import AUTH, Server, grpc_raw_stream, png, record, rest_post, to_proto

pytestmark = pytest.mark.timeout(600)
# camera-sized images: loading the dataset takes seconds on 2 cores (from S3 too, with fewer)
SEED_RECORDS = {"sqlite-local": 800, "postgres-s3": 120}


def camera_record(k: int) -> bytes:
    rec, images = record(["grasp", "push", "poke", "views"][k % 4], seed=k)
    return to_proto(
        rec, [(role, png(320, 240, seed=k * 7 + n)) for n, (role, _) in enumerate(images)]
    ).SerializeToString()


class Ingest(threading.Thread):
    """One robot sending records one by one as fast as it gets answers:
    (start, end, status) each."""

    def __init__(self, server: Server, robot: int):
        super().__init__(daemon=True)
        self.server, self.robot, self.stop, self.calls = server, robot, threading.Event(), []

    def run(self):
        with self.server.client() as client:
            k = 0
            while not self.stop.is_set():
                rec, images = record(
                    ["grasp", "push", "poke", "views"][k % 4], seed=100_000 * self.robot + k
                )
                rec["robot_id"] = f"during-{self.robot}"
                start = time.time()
                status = rest_post(client, rec, images).status_code
                self.calls.append((start, time.time(), status))
                k += 1


def p99(latencies: list[float]) -> float:
    return float(np.percentile(latencies, 99))


def test_ingest_goes_on_while_a_training_job_loads_its_dataset(tmp_path, request, backend_env):
    n_seed = SEED_RECORDS[request.node.callspec.params["backend_env"]]
    srv = Server(tmp_path, backend_env).start()
    try:
        seed = [camera_record(k) for k in range(n_seed)]
        assert len(grpc_raw_stream(srv.grpc_target, seed)) == n_seed
        robots = [Ingest(srv, n) for n in range(8)]
        for robot in robots:
            robot.start()
        time.sleep(6)  # ingest alone: the latency to compare with
        with srv.client() as client:
            posted = time.time()
            r = client.post(
                "/jobs/train",
                json={
                    "preset": "tiny",
                    "stage1_iters": 1,
                    "stage2_cycles": 1,
                    "batch_size": 4,
                    "evaluate": False,
                },
                headers=AUTH,
            )
            assert r.status_code == 202, r.text
            job_id = r.json()["job_id"]
            with client.stream(
                "GET", f"/jobs/{job_id}/events", headers=AUTH, timeout=300
            ) as events:
                for line in events.iter_lines():
                    if line.startswith("data:") and "dataset loaded" in line:
                        counts = json.loads(line[5:])["counts"]
                        break
            loaded = time.time()
            started = datetime.fromisoformat(
                client.get(f"/jobs/{job_id}", headers=AUTH).json()["started_at"]
            ).timestamp()
        time.sleep(1)
        for robot in robots:
            robot.stop.set()
            robot.join()
    finally:
        srv.stop()
    calls = [c for robot in robots for c in robot.calls]
    assert sum(counts.values()) > n_seed / 2  # it did load the records
    before = [end - start for start, end, _ in calls if end < posted]
    during = [
        end - start for start, end, _ in calls if start < loaded and end > started
    ]  # claimed -> loaded
    assert [s for _, _, s in calls if s >= 500] == []
    assert all(s == 201 for _, _, s in calls)
    assert len(before) > 20 and len(during) >= 5, (len(before), len(during), loaded - posted)
    print(
        f"load {loaded - started:.1f} s; ingest p99 before {p99(before) * 1000:.0f} ms, "
        f"during {p99(during) * 1000:.0f} ms ({len(during)} requests)"
    )
    # a writer the job blocked would wait for the whole load (seconds); sharing 2 cores with the
    # job's decoding, and with whatever else runs, can triple a p99 of ~100 ms without any lock
    # (measured under load: 387 ms against 101 during a 5.8 s load), so either bound will do
    assert p99(during) <= max(3 * p99(before), 0.2 * (loaded - started)), (
        p99(before),
        p99(during),
        loaded - started,
    )
