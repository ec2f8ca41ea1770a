"""Faults of the service's own machine, on a live `curiosity serve`: the SQLite file made read-only,
the API process killed in the middle of a promote, idle connections held open by the hundred."""

import asyncio
import selectors
import socket
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import psutil
import pytest

from curiosity.cli.polling import wait_until
from tests.support import (
    AUTH,
    NO_WORKER,
    HookedServer,
    Server,
    grpc_stream,
    pause_at,
    png,
    record,
    rest_post,
    settings_of,
    store_tiny_model,
    to_proto,
    wait_for_file,
    wait_job,
)

# jobs re-sent and models followed within a second, so that recovery shows in seconds
FAST = {
    "CURIOSITY_JOB_RESEND_S": "1",
    "CURIOSITY_REAPER_INTERVAL_S": "0.5",
    "CURIOSITY_MODEL_REFRESH_S": "0.3",
    "CURIOSITY_GALLERY_SETTLE_S": "0",
    "CURIOSITY_LOADER_WORKERS": "0",
}


def immutable(path, on: bool) -> bool:
    """chattr +i / -i: read-only to every process, root's too (the tests run as root, whom a
    file's mode bits do not stop); False where the file system has no such flag."""
    return (
        subprocess.run(["chattr", "+i" if on else "-i", str(path)], capture_output=True).returncode
        == 0
    )


def test_a_read_only_sqlite_file_is_503_not_ready_and_recovers_when_writable(tmp_path):
    """Every write is refused while the file is read-only, on connections opened before as on new
    ones (two store processes hold both kinds), and taken again once it is writable, without a
    restart; reads go on throughout."""
    srv = Server(tmp_path, NO_WORKER, log_name="../serve.log").start()
    db_file = tmp_path / "curiosity.db"
    try:
        with srv.client() as client:
            assert rest_post(client, *record("grasp", seed=0)).status_code == 201
            if not immutable(db_file, True):
                pytest.skip("this file system has no immutable flag")
            try:
                for k in range(1, 7):
                    r = rest_post(client, *record("grasp", seed=k))
                    assert (
                        r.status_code == 503
                        and r.headers["content-type"] == "application/problem+json"
                    ), r.text
                    assert (
                        "storage is unavailable" in r.json()["detail"]
                        and str(tmp_path) not in r.text
                    )
                with pytest.raises(grpc.RpcError) as e:
                    grpc_stream(srv.grpc_target, [to_proto(*record("grasp", seed=7))])
                assert e.value.code() == grpc.StatusCode.UNAVAILABLE
                ready = client.get("/readyz")
                assert (
                    ready.status_code == 503 and ready.json()["checks"]["database"] == "read-only"
                ), ready.text
                assert client.get("/stats", headers=AUTH).json()["total"] == 1  # reads go on
                assert len(client.get("/interactions", headers=AUTH).json()["items"]) == 1
            finally:
                immutable(db_file, False)
            statuses = [
                rest_post(client, *record("grasp", seed=10 + k)).status_code for k in range(6)
            ]
            assert statuses == [201] * 6
            acks = grpc_stream(srv.grpc_target, [to_proto(*record("grasp", seed=20))])
            assert [a.status for a in acks] == [1]  # CREATED
            assert client.get("/readyz").status_code == 200
            assert client.get("/stats", headers=AUTH).json()["total"] == 8
    finally:
        immutable(db_file, False)
        srv.stop()


# where a promote can be cut short: while its transaction is open (the model marked, its index job
# not yet written), or once both are committed but before the job is handed to the broker
PROMOTE_CUT = {
    "before the commit": "curiosity.service.jobs.lifecycle:create_job",
    "after the commit, before the send": "curiosity.service.jobs.lifecycle:send_job",
}


@pytest.mark.timeout(400)
@pytest.mark.parametrize("cut", list(PROMOTE_CUT))
def test_an_api_process_killed_mid_promote_leaves_the_model_promoted_with_its_index_or_not_at_all(
    tmp_path, backend_env, cut
):
    """kill -9 of the API process at a point of POST /models/{id}/promote, then a restart (with a
    worker): either nothing of the promote remains, or the model is promoted and its index job is
    there, which the reaper sends again, so that it ends with its index. Never promoted without
    an index on its way."""
    env = FAST | backend_env
    marker = tmp_path / "paused"
    srv = HookedServer(
        tmp_path, env | NO_WORKER, log_name="serve-cut.log", hook=pause_at(PROMOTE_CUT[cut], marker)
    )
    srv.start()
    try:
        with srv.client() as client:
            seeded = [record("grasp", seed=k) for k in range(4)]
            assert all(rest_post(client, *r).status_code == 201 for r in seeded)
        model_id = store_tiny_model(settings_of(tmp_path, env))

        def promote() -> None:
            try:
                httpx.post(f"{srv.url}/models/{model_id}/promote", headers=AUTH, timeout=120)
            except httpx.HTTPError:  # the process is killed under it
                pass

        asking = threading.Thread(target=promote)
        asking.start()
        wait_for_file(marker, srv.proc)
        srv.kill()
        asking.join()
    finally:
        srv.stop()

    again = Server(tmp_path, env, log_name="serve-again.log").start()
    try:
        with again.client() as client:
            promoted = client.get("/models", headers=AUTH).json()["promoted"] == model_id
            index_jobs = [
                j
                for j in client.get("/jobs", headers=AUTH).json()["items"]
                if j["kind"] == "index" and j["config"]["model_id"] == model_id
            ]
            assert promoted == bool(index_jobs), index_jobs  # never one without the other
            if cut == "before the commit":
                assert not promoted
                index_jobs = [
                    client.post(f"/models/{model_id}/promote", headers=AUTH).json()["index_job_id"]
                ]
            else:
                assert promoted and [j["status"] for j in index_jobs] == ["queued"]
                index_jobs = [index_jobs[0]["id"]]
            assert wait_job(client, index_jobs[0], timeout=180)["status"] == "succeeded"
            model = client.get(f"/models/{model_id}", headers=AUTH).json()
            assert model["promoted"] and model["gallery"], model
            # the API process takes the index in within CURIOSITY_MODEL_REFRESH_S
            r = wait_until(
                lambda: client.post(
                    "/retrieve", files={"image": ("q.png", png(seed=0), "image/png")}, headers=AUTH
                ),
                lambda r: r.status_code != 503,
                timeout=30,
                interval=0.1,
            )
            assert (
                r.status_code == 200 and r.json()["model_id"] == model_id and r.json()["neighbors"]
            ), r.text
    finally:
        again.stop()


def server_rss(srv: Server) -> int:
    """Bytes resident in the API process and its store processes."""
    proc = psutil.Process(srv.proc.pid)
    return proc.memory_info().rss + sum(
        child.memory_info().rss for child in proc.children(recursive=True)
    )


def lifetimes_of_idle_sockets(port: int, n: int, timeout: float) -> list[float]:
    """Open `n` TCP connections that send nothing; how long each lived until the server closed it
    (None for one still open after `timeout` s)."""
    selector, opened = selectors.DefaultSelector(), time.monotonic()
    for _ in range(n):
        sock = socket.create_connection(("127.0.0.1", port))
        selector.register(sock, selectors.EVENT_READ)
    lived: list[float | None] = []
    while selector.get_map() and time.monotonic() < opened + timeout:
        for key, _ in selector.select(timeout=0.1):
            try:
                data = key.fileobj.recv(4096)
            except OSError:
                data = b""
            if data:  # the 408 (REST), or HTTP/2 frames (gRPC): the close comes next
                continue
            lived.append(time.monotonic() - opened)
            selector.unregister(key.fileobj)
            key.fileobj.close()
    for key in list(selector.get_map().values()):
        lived.append(None)
        key.fileobj.close()
    return lived


async def idle_streams(target: str, n: int, timeout: float) -> list[tuple[float | None, str]]:
    """Open `n` Ingest streams (a channel each) that send no record; when and how
    the server ended each."""
    channels = [grpc.aio.insecure_channel(target) for _ in range(n)]
    calls = [
        ch.stream_stream("/curiosity.v1.IngestService/Ingest")(
            metadata=[("authorization", AUTH["Authorization"])]
        )
        for ch in channels
    ]
    opened = time.monotonic()

    async def ended(call):
        try:
            code = await asyncio.wait_for(call.code(), timeout)
            return time.monotonic() - opened, code.name
        except asyncio.TimeoutError:
            call.cancel()
            return None, "still open"

    try:
        return await asyncio.gather(*(ended(call) for call in calls))
    finally:
        for ch in channels:
            await ch.close()


def test_idle_connections_are_closed_by_their_timeouts_and_cost_bounded_memory(tmp_path):
    """While a robot posts records: 300 TCP connections to the REST port and 50 to the gRPC port
    that send nothing are closed after CURIOSITY_HEADER_TIMEOUT_S (REST answers 408 first), and
    50 Ingest streams that send no record are ended DEADLINE_EXCEEDED after
    CURIOSITY_GRPC_IDLE_TIMEOUT_S. Every record is stored; once a first such wave has grown the
    allocator's arenas and the gRPC thread pool, a second wave costs less than 64 KiB a connection
    while it is held. (bench/idle_connections.py: 2,000 and 200, timed.)"""
    header_s, idle_s = 1.0, 2.0
    srv = Server(
        tmp_path,
        NO_WORKER
        | {
            "CURIOSITY_HEADER_TIMEOUT_S": str(header_s),
            "CURIOSITY_GRPC_IDLE_TIMEOUT_S": str(idle_s),
        },
    ).start()

    def idle_wave():
        with ThreadPoolExecutor(3) as pool:
            rest = pool.submit(lifetimes_of_idle_sockets, srv.port, 300, header_s + 10)
            raw_grpc = pool.submit(lifetimes_of_idle_sockets, srv.grpc_port, 50, header_s + 10)
            streams = pool.submit(asyncio.run, idle_streams(srv.grpc_target, 50, idle_s + 10))
            return rest.result(), raw_grpc.result(), streams.result()

    try:
        with srv.client() as client:
            for k in range(5):  # the store processes warm
                assert rest_post(client, *record("grasp", seed=k)).status_code == 201
            peak, holding, statuses = [0], threading.Event(), []

            def robot():
                with srv.client() as own:
                    while not holding.is_set():
                        statuses.append(
                            rest_post(own, *record("grasp", seed=5 + len(statuses))).status_code
                        )
                        peak[0] = max(peak[0], server_rss(srv))

            sender = threading.Thread(target=robot)
            sender.start()
            waves = [idle_wave()]
            before = peak[0] = server_rss(srv)
            waves.append(idle_wave())
            holding.set()
            sender.join()
            # the event loop's timers keep milliseconds from a time read at the start of each turn:
            # one may fire a few milliseconds before its delay is up as a client measures it
            early = 0.05
            for rest, raw_grpc, streams in waves:
                assert all(t is not None and header_s - early <= t < header_s + 3 for t in rest), (
                    sorted(rest, key=str)
                )
                assert all(t is not None and t < header_s + 3 for t in raw_grpc), sorted(
                    raw_grpc, key=str
                )[-5:]
                assert all(
                    code == "DEADLINE_EXCEEDED" and idle_s - early <= t < idle_s + 3
                    for t, code in streams
                ), streams[:5]
            assert peak[0] - before < 400 * (64 << 10), (before, peak[0])
            assert statuses and set(statuses) == {201}
            assert client.get("/stats", headers=AUTH).json()["total"] == 5 + len(statuses)
    finally:
        srv.stop()
