"""Idle connections held open by the thousand while a well-behaved robot ingests.

A live `curiosity serve` (embedded default, no worker). Two robots, one over REST (one multipart
POST at a time on a kept-alive connection) and one over a gRPC stream (the next record once the
last is acked), each send `--records` grasps per round. Rounds alternate: quiet (nothing else),
then held: `--http` TCP connections that send nothing and `--grpc` Ingest streams (a channel,
so an HTTP/2 connection, each) that send no record, opened before the robots start. The server
closes an idle HTTP connection after CURIOSITY_HEADER_TIMEOUT_S (`--header-timeout`) and ends an
idle stream after CURIOSITY_GRPC_IDLE_TIMEOUT_S (`--grpc-idle-timeout`); the holders open another
at once, so that as many stay held throughout, and time how long each one lived.

Figures: each robot's p50/p99 per kind of round (medians over rounds) and the ratio of held p99
to quiet p99 (measured in this run); the server's memory (RSS of the API process and its store
processes) before, at its peak while held and after, per round, and the most a round grew per
idle connection; how long the server kept idle HTTP connections and gRPC streams.

    python bench/idle_connections.py [--http 2000] [--grpc 200] [--records 200] [--rounds 2]
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import asyncio
import json
import queue
import resource
import selectors
import socket
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import grpc
import httpx
import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import emit, encode_png, fmt_table, median, scene  # noqa: E402
from curiosity.cli.local import LocalService  # noqa: E402
from curiosity.robot.records import Grasp, Image, Record  # noqa: E402
from curiosity.v1 import ingest_pb2 as pb  # noqa: E402

KEY = "bench-admin-key"
METADATA = [("authorization", f"Bearer {KEY}")]
IMAGE = encode_png(scene(0, 160, 120))  # one camera-like frame (content-addressed: stored once)


def make_record(robot: str) -> Record:
    return Record(
        "grasp",
        robot,
        [Image("image", IMAGE)],
        Grasp(80.0, 60.0, 30.0, True),
        object_id="obj-1",
        id=str(uuid.uuid4()),
    )


def raise_open_files(need: int) -> int:
    """The soft limit on open files raised to what is needed (at most the hard limit); the server,
    started after, inherits it. The limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(hard, max(soft, need))
    resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
    return want


def server_rss(server: LocalService) -> int:
    """Bytes resident in the API process and its children (the store processes)."""
    proc = psutil.Process(server.proc.pid)
    total = proc.memory_info().rss
    for child in proc.children(recursive=True):
        try:
            total += child.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total


class IdleHttp(threading.Thread):
    """`n` TCP connections to the REST port that never send a byte, each opened again as soon as
    the server closes it; the lifetimes of those it closed."""

    def __init__(self, port: int, n: int):
        super().__init__(daemon=True)
        self.port, self.n = port, n
        self.lifetimes: list[float] = []
        self.refused = 0
        self.stopping = threading.Event()
        self.opened = threading.Event()
        self.selector = selectors.DefaultSelector()

    def _open(self) -> None:
        sock = socket.socket()
        sock.setblocking(False)
        sock.connect_ex(("127.0.0.1", self.port))
        self.selector.register(sock, selectors.EVENT_READ, time.monotonic())

    def run(self) -> None:
        for k in range(self.n):
            self._open()
            if k % 200 == 199:  # in steps, as clients arrive, not one SYN flood
                time.sleep(0.05)
        self.opened.set()
        while not self.stopping.is_set():
            for key, _ in self.selector.select(timeout=0.2):
                sock = key.fileobj
                try:
                    data = sock.recv(4096)
                except OSError:
                    data = b""
                    self.refused += 1
                if data and not data.startswith(b"HTTP/1.1 408"):
                    continue
                self.lifetimes.append(time.monotonic() - key.data)
                self.selector.unregister(sock)
                sock.close()
                self._open()
        for key in list(self.selector.get_map().values()):
            key.fileobj.close()
        self.selector.close()


class IdleStreams(threading.Thread):
    """`n` gRPC Ingest streams, a channel each, that send no record, each opened again as soon as
    the server ends it; how long each one it ended lived, and with what code."""

    def __init__(self, target: str, n: int):
        super().__init__(daemon=True)
        self.target, self.n = target, n
        self.opened = threading.Event()
        self.ended: list[
            tuple[float, str]
        ] = []  # (seconds open, status code) of streams the server ended
        self.loop = asyncio.new_event_loop()
        self.stopping: asyncio.Event | None = None

    def run(self) -> None:
        self.loop.run_until_complete(self._hold())

    async def _open(self):
        channel = grpc.aio.insecure_channel(self.target)
        call = channel.stream_stream(
            "/curiosity.v1.IngestService/Ingest",
            request_serializer=None,
            response_deserializer=pb.Ack.FromString,
        )(metadata=METADATA)
        await call.wait_for_connection()
        return channel, call, time.monotonic()

    async def _slot(self, first) -> None:
        channel, call, since = first
        while True:
            ending = asyncio.ensure_future(call.code())
            await asyncio.wait(
                [ending, asyncio.ensure_future(self.stopping.wait())],
                return_when=asyncio.FIRST_COMPLETED,
            )
            if self.stopping.is_set():
                call.cancel()
                await channel.close()
                return
            self.ended.append((time.monotonic() - since, ending.result().name))
            await channel.close()
            channel, call, since = await self._open()

    async def _hold(self) -> None:
        self.stopping = asyncio.Event()
        first = await asyncio.gather(*(self._open() for _ in range(self.n)))
        self.opened.set()
        await asyncio.gather(*(self._slot(f) for f in first))

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.stopping.set)
        self.join(30)


def rest_robot(server: LocalService, n: int) -> list[float]:
    times = []
    with httpx.Client(
        base_url=server.url, timeout=60, headers={"Authorization": f"Bearer {KEY}"}
    ) as client:
        for _ in range(n):
            rec = make_record("rest-robot")
            files = [
                ("record", (None, json.dumps(rec.to_json()), "application/json")),
                ("image", ("i.png", IMAGE, "image/png")),
            ]
            start = time.perf_counter()
            r = client.post("/interactions", files=files)
            times.append(time.perf_counter() - start)
            assert r.status_code == 201, r.text
    return times


def grpc_robot(server: LocalService, n: int) -> list[float]:
    times, sent, acked = [], queue.Queue(), threading.Event()
    acked.set()

    def records():
        for _ in range(n):
            acked.wait()
            acked.clear()
            sent.put(time.perf_counter())
            yield make_record("grpc-robot").to_proto().SerializeToString()

    with grpc.insecure_channel(server.grpc_target) as channel:
        call = channel.stream_stream(
            "/curiosity.v1.IngestService/Ingest",
            request_serializer=None,
            response_deserializer=pb.Ack.FromString,
        )
        for ack in call(records(), metadata=METADATA, timeout=600):
            times.append(time.perf_counter() - sent.get())
            assert ack.status == pb.Ack.CREATED, ack
            acked.set()
    return times


def spread(seconds: list[float]) -> dict:
    """How many, and the least, median and most seconds (None when there are none)."""
    if not seconds:
        return {"count": 0, "min_s": None, "median_s": None, "max_s": None}
    return {
        "count": len(seconds),
        "min_s": round(min(seconds), 2),
        "median_s": round(float(np.median(seconds)), 2),
        "max_s": round(max(seconds), 2),
    }


def p(times: list[float], q: float) -> float:
    return float(np.percentile(np.array(times) * 1e3, q))


class PeakMemory(threading.Thread):
    """The server's largest RSS, sampled every 0.2 s until `stop()`."""

    def __init__(self, server: LocalService):
        super().__init__(daemon=True)
        self.server, self.peak, self.done = server, 0, threading.Event()
        self.start()

    def run(self) -> None:
        while not self.done.wait(0.2):
            self.peak = max(self.peak, server_rss(self.server))

    def stop(self) -> int:
        self.done.set()
        self.join()
        return self.peak


def robots(server: LocalService, n: int) -> dict[str, list[float]]:
    return {"rest": rest_robot(server, n), "grpc": grpc_robot(server, n)}


def held_round(server: LocalService, args, figures: dict) -> dict[str, list[float]]:
    """The robots while idle connections and streams are held (past both timeouts, so that the
    server's closes are seen); the server's memory and what it closed, into `figures`."""
    figures["before"].append(server_rss(server))
    http, streams = IdleHttp(server.port, args.http), IdleStreams(server.grpc_target, args.grpc)
    for holder in (http, streams):
        holder.start()
    for holder in (http, streams):
        holder.opened.wait(120)
    time.sleep(1)  # the server has accepted them all
    since, memory = time.monotonic(), PeakMemory(server)
    times = robots(server, args.records)
    time.sleep(
        max(0.0, since + 1.5 * max(args.header_timeout, args.grpc_idle_timeout) - time.monotonic())
    )
    figures["peak"].append(memory.stop())
    http.stopping.set()
    http.join(30)
    streams.stop()
    figures["lifetimes"] += http.lifetimes
    figures["reset"] += http.refused
    figures["stream_ends"] += streams.ended
    time.sleep(2)
    figures["after"].append(server_rss(server))
    return times


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--http", type=int, default=2000, help="idle HTTP connections held")
    parser.add_argument("--grpc", type=int, default=200, help="idle gRPC streams held")
    parser.add_argument("--records", type=int, default=200, help="records each robot sends a round")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of each kind, alternating")
    parser.add_argument(
        "--header-timeout", type=float, default=10.0, help="CURIOSITY_HEADER_TIMEOUT_S"
    )
    parser.add_argument(
        "--grpc-idle-timeout", type=float, default=10.0, help="CURIOSITY_GRPC_IDLE_TIMEOUT_S"
    )
    args = parser.parse_args()
    files = raise_open_files(2 * (args.http + args.grpc) + 1024)
    results: dict[str, dict[str, list]] = {
        "quiet": {"rest": [], "grpc": []},
        "held": {"rest": [], "grpc": []},
    }
    seen = {"before": [], "peak": [], "after": [], "lifetimes": [], "reset": 0, "stream_ends": []}
    with tempfile.TemporaryDirectory() as tmp:
        env = {
            "CURIOSITY_START_WORKER": "false",
            "CURIOSITY_HEADER_TIMEOUT_S": str(args.header_timeout),
            "CURIOSITY_GRPC_IDLE_TIMEOUT_S": str(args.grpc_idle_timeout),
        }
        server = LocalService(Path(tmp), env, admin_key=KEY).start(timeout=300)
        try:
            robots(server, 5)  # the store processes warm, before the clock
            for _ in range(args.rounds):
                quiet = robots(server, args.records)
                held = held_round(server, args, seen)
                for kind, times in (("quiet", quiet), ("held", held)):
                    for transport in ("rest", "grpc"):
                        results[kind][transport].append(times[transport])
        finally:
            server.stop()
    memory = {k: seen[k] for k in ("before", "peak", "after")}
    lifetimes, stream_ends, refused = seen["lifetimes"], seen["stream_ends"], seen["reset"]

    def round_median(kind, transport, q):
        return median([p(times, q) for times in results[kind][transport]])

    rows, figures = (
        [],
        {
            "http_idle": args.http,
            "grpc_idle": args.grpc,
            "records_per_round": args.records,
            "rounds": args.rounds,
            "header_timeout_s": args.header_timeout,
            "grpc_idle_timeout_s": args.grpc_idle_timeout,
            "open_files_limit": files,
        },
    )
    for transport in ("rest", "grpc"):
        quiet99, held99 = round_median("quiet", transport, 99), round_median("held", transport, 99)
        rows.append(
            [
                transport,
                f"{round_median('quiet', transport, 50):.1f}",
                f"{quiet99:.1f}",
                f"{round_median('held', transport, 50):.1f}",
                f"{held99:.1f}",
                f"{held99 / quiet99:.2f}",
            ]
        )
        figures[transport] = {
            "quiet_p50_ms": round(round_median("quiet", transport, 50), 2),
            "quiet_p99_ms": round(quiet99, 2),
            "held_p50_ms": round(round_median("held", transport, 50), 2),
            "held_p99_ms": round(held99, 2),
            "p99_ratio": round(held99 / quiet99, 3),
        }
    mib = 2**20
    # per round: RSS rarely goes down (the allocator keeps what it had), so the bound is each
    # round's growth while held, and that no round starts higher than the last one ended
    grew = [peak - before for before, peak in zip(memory["before"], memory["peak"])]
    per_connection_kib = max(grew) / (args.http + args.grpc) / 1024
    figures["memory_mib"] = {
        k: [round(v / mib, 1) for v in memory[k]] for k in ("before", "peak", "after")
    } | {
        "most_growth_held": round(max(grew) / mib, 1),
        "per_idle_connection_kib": round(per_connection_kib, 1),
    }
    figures["http_closed"] = spread(lifetimes) | {"reset": refused}
    figures["grpc_ended"] = spread([t for t, _ in stream_ends]) | {
        "codes": sorted({c for _, c in stream_ends})
    }
    print(
        fmt_table(
            [
                "robot",
                "quiet p50 ms",
                "quiet p99 ms",
                "held p50 ms",
                "held p99 ms",
                "p99 held/quiet",
            ],
            rows,
        )
    )
    for k, (before, peak, after) in enumerate(
        zip(*(memory[k] for k in ("before", "peak", "after")))
    ):
        print(
            f"server memory, round {k + 1}: {before / mib:.0f} MiB before, {peak / mib:.0f} MiB "
            f"peak with {args.http} idle HTTP connections and {args.grpc} idle gRPC streams, "
            f"{after / mib:.0f} MiB after"
        )
    print(
        f"most growth while held: {max(grew) / mib:.1f} MiB, {per_connection_kib:.1f} KiB an "
        "idle connection"
    )
    for what, timeout, seen_ in (
        ("idle HTTP connections closed", args.header_timeout, figures["http_closed"]),
        ("idle gRPC streams ended", args.grpc_idle_timeout, figures["grpc_ended"]),
    ):
        print(
            f"{what} by the server: {seen_['count']}, after {seen_['min_s']}-{seen_['max_s']} s "
            f"(median {seen_['median_s']} s; timeout {timeout:g} s)"
        )
    emit(figures)


if __name__ == "__main__":
    main()
