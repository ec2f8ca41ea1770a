"""Storage faults are named: a full disk is 507 problem+json (gRPC RESOURCE_EXHAUSTED), a read-only
blob folder 503 (gRPC UNAVAILABLE), with no path or exception text in any answer; /readyz sees them,
and the connection stays usable after an error answer. Run on small tmpfs mounts (root only)."""

import subprocess

import grpc
import httpx
import pytest

from tests.support import (
    ADMIN_KEY,
    NO_WORKER,
    Server,
    grpc_stream,
    png,
    record,
    rest_post,
    to_proto,
)

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}


def no_leak(text: str, *paths) -> None:
    assert "Traceback" not in text and "Errno" not in text and "OSError" not in text
    for p in paths:
        assert str(p) not in text


def test_a_full_disk_is_507_on_both_transports(tmp_path, tmpfs):
    data = tmpfs(6 << 20)  # the SQLite file and the blobs, on 6 MB
    srv = Server(
        data, {**NO_WORKER, "CURIOSITY_MIN_FREE_BYTES": str(1 << 20)}, log_name="../serve.log"
    ).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as client:  # one connection, kept
            statuses = []
            for k in range(60):  # 0.3 MB a record: the disk fills
                rec, _ = record("grasp", seed=k)
                r = rest_post(client, rec, [("image", png(320, 320, seed=k))])
                statuses.append(r.status_code)
                if r.status_code == 507:
                    break
            assert statuses[0] == 201 and statuses[-1] == 507 and set(statuses) <= {201, 507}, (
                statuses
            )
            assert (
                r.headers["content-type"] == "application/problem+json"
                and "full" in r.json()["detail"]
            )
            no_leak(r.text, data)
            assert (
                client.get("/stats", headers=AUTH).status_code == 200
            )  # the same connection goes on
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["disk"] != "ok"
            no_leak(ready.text, data)
        rec, _ = record("grasp", seed=999)
        with pytest.raises(grpc.RpcError) as e:
            grpc_stream(srv.grpc_target, [to_proto(rec, [("image", png(320, 320, seed=999))])])
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "full" in e.value.details()
        no_leak(e.value.details(), data)
    finally:
        srv.stop()


def test_a_read_only_blob_folder_is_503_on_both_transports(tmp_path, tmpfs):
    blobs = tmpfs(8 << 20)
    srv = Server(tmp_path / "data", {**NO_WORKER, "CURIOSITY_BLOB_URL": f"file://{blobs}"}).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as client:
            assert rest_post(client, *record("grasp", seed=1)).status_code == 201
            subprocess.run(["mount", "-o", "remount,ro", str(blobs)], check=True)
            r = rest_post(client, *record("grasp", seed=2))
            assert (
                r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
            ), r.text
            assert "unavailable" in r.json()["detail"]
            no_leak(r.text, blobs)
            assert client.get("/stats", headers=AUTH).json()["total"] == 1
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["blobs"] == "unreachable"
            no_leak(ready.text, blobs)
        with pytest.raises(grpc.RpcError) as e:
            grpc_stream(srv.grpc_target, [to_proto(*record("grasp", seed=3))])
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        no_leak(e.value.details(), blobs)
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(blobs)], capture_output=True)
        srv.stop()
