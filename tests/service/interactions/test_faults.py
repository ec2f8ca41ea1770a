"""Faults lose nothing and store nothing twice: a server killed mid-stream, orphan blobs."""

import os
import subprocess
import sys
import time

import grpc
import httpx
import psutil

from curiosity.v1 import ingest_pb2_grpc as pbg
from tests.support import ACK_STATUS, ADMIN_KEY, NO_WORKER, Server, png, record, rest_post, to_proto

N = 5000


def tiny_grasp(k: int):
    rec = {
        "id": f"00000000-0000-4000-8000-{k:012d}",
        "kind": "grasp",
        "robot_id": "sim-kill",
        "object_id": f"obj-{k % 50}",
        "captured_at": "2026-12-12T10:00:00Z",
        "meta": {},
        "grasp": {"u": 8, "v": 8, "theta_deg": float(k % 180), "success": k % 3 == 0},
    }
    return to_proto(rec, [("image", png(16, 16, seed=k))])


def stream_until_broken(target: str, messages, acked: set[str], on_ack=None) -> bool:
    """Stream `messages`, recording each ack; False if the connection broke first."""
    with grpc.insecure_channel(target) as channel:
        stub = pbg.IngestServiceStub(channel)
        try:
            for ack in stub.Ingest(
                iter(messages), metadata=[("authorization", f"Bearer {ADMIN_KEY}")], timeout=300
            ):
                assert ACK_STATUS[ack.status] in ("created", "duplicate"), ack.reason
                acked.add(ack.id)
                if on_ack:
                    on_ack(len(acked))
            return True
        except grpc.RpcError:
            return False


def test_kill_9_mid_stream_loses_nothing_and_stores_nothing_twice(tmp_path):
    messages = [tiny_grasp(k) for k in range(N)]
    srv = Server(tmp_path, NO_WORKER).start()
    acked: set[str] = set()
    killed_at = []

    def kill_midway(count):
        if count >= N // 3 and not killed_at:
            killed_at.append(count)
            srv.kill()

    completed = stream_until_broken(srv.grpc_target, messages, acked, kill_midway)
    assert not completed and N // 3 <= len(acked) < N
    srv = Server(tmp_path, NO_WORKER, port=srv.port, grpc_port=srv.grpc_port).start()
    try:
        # the client resends exactly what was not acked; some of it may have been committed unacked
        rest = [m for m in messages if m.id not in acked]
        assert stream_until_broken(srv.grpc_target, rest, acked)
        assert len(acked) == N
        stats = httpx.get(
            srv.url + "/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}
        ).json()
        assert stats["counts"]["grasp"] == N and stats["robots"] == {"sim-kill": N}
    finally:
        srv.stop()


def store_processes(srv: Server) -> list[psutil.Process]:
    return [
        p for p in psutil.Process(srv.proc.pid).children() if "spawn_main" in " ".join(p.cmdline())
    ]


def test_a_killed_store_process_is_replaced_and_loses_nothing(tmp_path):
    n = 1500
    messages = [tiny_grasp(100_000 + k) for k in range(n)]
    srv = Server(tmp_path, NO_WORKER).start()
    try:
        acked: set[str] = set()
        killed: list[int] = []

        def kill_a_store_process(count):
            if count >= n // 3 and not killed:
                victim = store_processes(srv)[0]
                killed.append(victim.pid)
                victim.kill()

        assert not stream_until_broken(
            srv.grpc_target, messages, acked, kill_a_store_process
        )  # UNAVAILABLE
        assert killed and n // 3 <= len(acked) < n
        for _ in range(3):  # the client resends what was not acked, on a new stream
            if len(acked) == n:
                break
            stream_until_broken(srv.grpc_target, [m for m in messages if m.id not in acked], acked)
        assert len(acked) == n
        with httpx.Client(
            base_url=srv.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}
        ) as http:
            assert http.get("/stats").json()["counts"]["grasp"] == n
            rec, images = record("grasp", seed=4242)
            assert rest_post(http, rec, images).status_code == 201  # REST goes on too
        replacements = [p.pid for p in store_processes(srv)]
        assert len(replacements) == 2 and killed[0] not in replacements
    finally:
        srv.stop()


def test_sweep_removes_only_orphan_blobs(tmp_path):
    from curiosity.service.storage.blobs import LocalBlobStore, sha256_hex

    srv = Server(tmp_path, NO_WORKER).start()
    try:
        rec_msg = tiny_grasp(1)
        assert stream_until_broken(srv.grpc_target, [rec_msg], set())
    finally:
        srv.stop()
    store = LocalBlobStore(tmp_path / "blobs")
    orphan = png(16, 16, seed=999)
    store.put(sha256_hex(orphan), orphan)  # as if the server died between blob and commit
    kept = sha256_hex(rec_msg.images[0].data)
    past = time.time() - 7200
    for key in (sha256_hex(orphan), kept):
        os.utime(store._path(key), (past, past))

    run = lambda *a: (
        subprocess.run(
            [
                sys.executable,
                "-m",
                "curiosity.cli",
                "blobs",
                "sweep",
                "--data-dir",
                str(tmp_path),
                *a,
            ],  # noqa: E731
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert "would remove 1" in run("--dry-run") and store.exists(sha256_hex(orphan))
    assert "removed 1" in run()
    assert not store.exists(sha256_hex(orphan)) and store.exists(kept)
