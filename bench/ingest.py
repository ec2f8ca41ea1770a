"""Ingest throughput with 224x224 images on the embedded default (SQLite + a blob directory).

Baseline: the same kind of records written straight through the storage layer in-process (the
domain function, batches of 64), before and after the server's runs (their mean). Then REST with
concurrent clients and gRPC streams against a live `curiosity serve`. Client and server share
this machine's cores, as they would on one box.

    python bench/ingest.py [--records N]
Prints a table, then one JSON object of the figures as the last line."""

import argparse
import asyncio
import json
import shutil
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from curiosity.cli.local import LocalService  # noqa: E402
from curiosity.robot.records import Record  # noqa: E402
from curiosity.robot.transports import raw_ingest  # noqa: E402

ADMIN_KEY = "bench-admin-key"
NO_WORKER = {"CURIOSITY_START_WORKER": "false"}  # these measurements run no jobs


def scene(k: int, size: int = 224) -> bytes:
    """A distinct tabletop-like image per record: smooth background, an object, sensor noise."""
    rng = np.random.default_rng(k)
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([(x * 0.3 + 60), (y * 0.25 + 80), np.full_like(x, 120.0)], -1)
    cx, cy, r = rng.integers(60, 164, 2).tolist() + [int(rng.integers(15, 40))]
    cv2.rectangle(
        img, (cx - r, cy - r // 2), (cx + r, cy + r // 2), rng.integers(0, 255, 3).tolist(), -1
    )
    img += rng.normal(0, 4, img.shape)
    return cv2.imencode(".png", np.clip(img, 0, 255).astype(np.uint8))[1].tobytes()


def records(n: int, offset: int) -> list[tuple[dict, list[tuple[str, bytes]]]]:
    out = []
    for k in range(offset, offset + n):
        rec = {
            "id": str(uuid.UUID(int=k + 1)),
            "kind": "grasp",
            "robot_id": "bench",
            "object_id": f"obj-{k % 100}",
            "captured_at": "2026-12-12T10:00:00Z",
            "meta": {},
            "grasp": {"u": 112, "v": 112, "theta_deg": float(k % 180), "success": bool(k % 2)},
        }
        out.append((rec, [("image", scene(k))]))
    return out


def megabytes(batch) -> float:
    return sum(len(d) for _, imgs in batch for _, d in imgs) / 1e6


def bench_storage(batch, data_dir: Path) -> float:
    import os

    os.environ["CURIOSITY_DATA_DIR"] = str(data_dir)
    from curiosity.service.config import get_settings
    from curiosity.service.interactions.ingest import ImagePart, Submission, ingest
    from curiosity.service.interactions.schema import parse_record
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.db import Database

    settings = get_settings()
    db, blobs = Database(settings), make_blob_store(settings)
    start = time.perf_counter()
    for i in range(0, len(batch), 64):
        subs = [
            Submission(parse_record(r), [ImagePart(role, d) for role, d in imgs])
            for r, imgs in batch[i : i + 64]
        ]
        outcomes = ingest(db, blobs, subs)
        assert all(o.status == "created" for o in outcomes)
    elapsed = time.perf_counter() - start
    db.dispose()
    return elapsed


BOUNDARY = "curiositybench"


def raw_post(rec: dict, images: list[tuple[str, bytes]]) -> bytes:
    """A whole POST /interactions request, built before the clock starts."""
    parts = [
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="record"\r\n'
        f"Content-Type: application/json\r\n\r\n{json.dumps(rec)}\r\n".encode()
    ]
    for role, data in images:
        parts.append(
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{role}"; '
            f'filename="{role}.png"\r\n'
            f"Content-Type: image/png\r\n\r\n".encode()
            + data
            + b"\r\n"
        )
    body = b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()
    head = (
        f"POST /interactions HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {ADMIN_KEY}\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    return head.encode() + body


def bench_rest(server: LocalService, batch, clients: int) -> float:
    """Concurrent keep-alive clients on one event loop, each sending its share of the records: a
    lean client, so that the 2 cores measure the server rather than an HTTP library."""
    requests = [raw_post(rec, imgs) for rec, imgs in batch]

    async def client(chunk: list[bytes]) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        try:
            for request in chunk:
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                length = next(
                    int(line.split(b":", 1)[1])
                    for line in head.split(b"\r\n")
                    if line.lower().startswith(b"content-length:")
                )
                body = await reader.readexactly(length)
                if not head.startswith(b"HTTP/1.1 201"):
                    raise RuntimeError(f"POST /interactions: {head[:40]!r} {body[:200]!r}")
        finally:
            writer.close()

    async def run():
        await asyncio.gather(*(client(requests[i::clients]) for i in range(clients)))

    start = time.perf_counter()
    asyncio.run(run())
    return time.perf_counter() - start


def bench_grpc(server: LocalService, batch, streams: int) -> float:
    messages = [Record.from_json(r, imgs).to_proto().SerializeToString() for r, imgs in batch]
    chunks = [messages[i::streams] for i in range(streams)]
    results = []
    threads = [
        threading.Thread(
            target=lambda c=c: results.append(raw_ingest(server.grpc_target, c, ADMIN_KEY))
        )
        for c in chunks
    ]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - start
    assert sum(len(r) for r in results) == len(messages) and all(
        a.status == 1 for r in results for a in r
    )
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--records", type=int, default=1200, help="records per measurement")
    args = parser.parse_args()
    n = args.records
    work = Path(tempfile.mkdtemp(prefix="curiosity-bench-"))
    names = ["storage", "rest4", "rest16", "rest64", "grpc1", "grpc2", "storage_after"]
    print(
        f"preparing {len(names) * n} distinct records with 224x224 PNG images ...", file=sys.stderr
    )
    sets = {name: records(n, i * n) for i, name in enumerate(names)}
    rows = []
    try:
        t = bench_storage(sets["storage"], work / "direct")
        rows.append(("storage layer, in-process (baseline)", n / t, megabytes(sets["storage"]) / t))
        (work / "served").mkdir()
        server = LocalService(work / "served", NO_WORKER, admin_key=ADMIN_KEY).start()
        try:
            for name, clients in (("rest4", 4), ("rest16", 16), ("rest64", 64)):
                t = bench_rest(server, sets[name], clients)
                rows.append(
                    (f"REST, {clients} concurrent clients", n / t, megabytes(sets[name]) / t)
                )
            for name, streams in (("grpc1", 1), ("grpc2", 2)):
                t = bench_grpc(server, sets[name], streams)
                rows.append((f"gRPC, {streams} stream(s)", n / t, megabytes(sets[name]) / t))
        finally:
            server.stop()
        t = bench_storage(sets["storage_after"], work / "direct")
        after = (n / t, megabytes(sets["storage_after"]) / t)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # the baseline is the mean of a run before the server's and one after: load that comes and goes
    # on a shared machine then weighs on both sides alike
    before = rows[0]
    rows[0] = (
        "storage layer, in-process (baseline)",
        (before[1] + after[0]) / 2,
        (before[2] + after[1]) / 2,
    )
    print(f"baseline before the server's runs {before[1]:.0f} records/s, after {after[0]:.0f}")
    base = rows[0][1]
    print(f"\n{'path':40} {'records/s':>10} {'MB/s':>8} {'x baseline':>11}")
    for name, rps, mbs in rows:
        print(f"{name:40} {rps:10.0f} {mbs:8.1f} {rps / base:11.2f}")
    figures = {
        "records": n,
        "image": "224x224 png",
        "mean_image_kb": round(megabytes(sets["storage"]) * 1000 / n, 1),
    }
    for (_, rps, mbs), key in zip(
        rows, ["storage", "rest_4", "rest_16", "rest_64", "grpc_1", "grpc_2"]
    ):
        figures[f"{key}_records_per_s"] = round(rps, 1)
        figures[f"{key}_mb_per_s"] = round(mbs, 2)
        figures[f"{key}_ratio"] = round(rps / base, 3)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
