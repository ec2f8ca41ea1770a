"""50 robots for 60 s against a live `curiosity serve` on the embedded default: half send over REST
(one multipart POST at a time), half over gRPC (one stream each, the next record once the last is
acked), every robot as fast as it is answered. Reports each transport's p50/p99 latency and rate,
every answer that was not created, and checks that the stored rows equal the acknowledged records.

    python bench/robots_load.py [--robots 50] [--seconds 60] [--backend sqlite|postgres URL]
Prints a table, then one JSON object of the figures as the last line."""

import argparse
import json
import queue
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import grpc
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import emit, encode_png, fmt_table, scene  # noqa: E402
from curiosity.cli.local import LocalService  # noqa: E402
from curiosity.robot.records import Grasp, Image, Record  # noqa: E402
from curiosity.v1 import ingest_pb2 as pb  # noqa: E402

ADMIN_KEY = "bench-admin-key"
IMAGES = [
    encode_png(scene(k, 160, 120)) for k in range(64)
]  # camera-like frames, shared (content-addressed)


def make_record(robot: str, k: int) -> Record:
    return Record(
        "grasp",
        robot,
        [Image("image", IMAGES[k % len(IMAGES)])],
        Grasp(80.0, 60.0, float(k % 180), k % 2 == 0),
        object_id=f"obj-{k % 40}",
        id=str(uuid.uuid4()),
    )


class Robot(threading.Thread):
    def __init__(self, server: LocalService, name: str, transport: str, until: float):
        super().__init__(daemon=True)
        self.server, self.name, self.transport, self.until = server, name, transport, until
        self.latencies: list[float] = []
        self.answers: Counter = Counter()

    def run(self):
        (self._rest if self.transport == "rest" else self._grpc)()

    def _rest(self):
        headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
        with httpx.Client(base_url=self.server.url, timeout=60) as client:
            k = 0
            while time.monotonic() < self.until:
                rec = make_record(self.name, k)
                files = [("record", (None, json.dumps(rec.to_json()), "application/json"))] + [
                    (img.role, (f"{img.role}.png", img.data, "image/png")) for img in rec.images
                ]
                start = time.monotonic()
                try:
                    status = client.post("/interactions", files=files, headers=headers).status_code
                except httpx.HTTPError as e:
                    status = type(e).__name__
                self.latencies.append(time.monotonic() - start)
                self.answers["created" if status == 201 else str(status)] += 1
                k += 1

    def _grpc(self):
        sent: queue.Queue = queue.Queue()
        acked = threading.Event()
        acked.set()

        def records():
            k = 0
            while time.monotonic() < self.until:
                acked.wait()
                acked.clear()
                sent.put(time.monotonic())
                yield make_record(self.name, k).to_proto().SerializeToString()
                k += 1

        with grpc.insecure_channel(self.server.grpc_target) as channel:
            call = channel.stream_stream(
                "/curiosity.v1.IngestService/Ingest",
                request_serializer=lambda b: b,
                response_deserializer=pb.Ack.FromString,
            )
            try:
                for ack in call(
                    records(), metadata=[("authorization", f"Bearer {ADMIN_KEY}")], timeout=600
                ):
                    self.latencies.append(time.monotonic() - sent.get())
                    self.answers[pb.Ack.Status.Name(ack.status).lower()] += 1
                    acked.set()
            except grpc.RpcError as e:
                self.answers[e.code().name] += 1


def percentile(xs, q) -> float:
    return float(np.percentile(xs, q) * 1000) if xs else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=60)
    parser.add_argument(
        "--database-url", default=None, help="PostgreSQL URL (default: the embedded SQLite)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = {"CURIOSITY_START_WORKER": "false"}
        if args.database_url:
            env["CURIOSITY_DATABASE_URL"] = args.database_url
        server = LocalService(Path(tmp), env, admin_key=ADMIN_KEY).start(timeout=300)
        try:
            warm = make_record(
                "warm-up", 0
            )  # the store processes are started (and imported) before the clock
            httpx.post(
                server.url + "/interactions",
                headers={"Authorization": f"Bearer {ADMIN_KEY}"},
                timeout=120,
                files=[
                    ("record", (None, json.dumps(warm.to_json()), "application/json")),
                    ("image", ("i.png", IMAGES[0], "image/png")),
                ],
            )
            until = time.monotonic() + args.seconds
            robots = [
                Robot(server, f"load-{n}", "rest" if n % 2 == 0 else "grpc", until)
                for n in range(args.robots)
            ]
            for robot in robots:
                robot.start()
            for robot in robots:
                robot.join()
            stats = httpx.get(
                server.url + "/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=60
            ).json()
        finally:
            server.stop()
    rows, figures = [], {"robots": args.robots, "seconds": args.seconds}
    for transport in ("rest", "grpc"):
        group = [r for r in robots if r.transport == transport]
        lat = [x for r in group for x in r.latencies]
        answers = sum((r.answers for r in group), Counter())
        rows.append(
            [
                transport,
                len(group),
                answers["created"],
                f"{answers['created'] / args.seconds:.0f}",
                f"{percentile(lat, 50):.0f}",
                f"{percentile(lat, 99):.0f}",
                ", ".join(f"{k} {v}" for k, v in answers.items() if k != "created") or "none",
            ]
        )
        other = {k: v for k, v in answers.items() if k != "created"}
        figures[transport] = {
            "created": answers["created"],
            "p50_ms": round(percentile(lat, 50), 1),
            "p99_ms": round(percentile(lat, 99), 1),
            "other_answers": other,
        }
    acknowledged = sum(r.answers["created"] for r in robots)
    stored = sum(n for robot, n in stats["robots"].items() if robot.startswith("load-"))
    figures.update(
        acknowledged=acknowledged, stored=stored, stored_equals_acknowledged=stored == acknowledged
    )
    print(
        fmt_table(
            ["transport", "robots", "created", "per s", "p50 ms", "p99 ms", "other answers"], rows
        )
    )
    print(
        f"stored rows {stored}, acknowledged records {acknowledged}: "
        f"{'equal' if stored == acknowledged else 'DIFFERENT'}"
    )
    emit(figures)
    if stored != acknowledged:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
