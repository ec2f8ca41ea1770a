"""What one request costs: p50/p99 over the wire against the same app called in-process.

One keep-alive client, one request at a time (no concurrency to hide a fixed cost behind):
- wire: a live `curiosity serve` (embedded default, no worker) over loopback, from a client that
  writes ready request bytes and reads each answer by its length;
- in-process: the same FastAPI app (curiosity.service.api.app.create_app, its own data directory)
  called as an ASGI app with a ready scope: every middleware, route and answer, no
  socket, no HTTP parsing.
Two clients: httpx (a user's client; its own cost is on both sides alike, and the ratio between
them is the figure guarded), and a lean pair (below) that shows the service's own cost.
Routes: `GET /healthz` (does nothing), `GET /stats` (one read of the database), `POST
/interactions` (one 224x224 PNG grasp, stored: a new record id each request). A fixed cost on the
wire (a delayed ACK: ~40 ms) shows as a ratio far above 1 on every route. Rounds alternate wire and
in-process; the figures are medians over rounds.

    python bench/latency.py [--requests 200] [--rounds 3]
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

# puts the repo on sys.path
from common import AUTH_KEY, emit, encode_png, fmt_table, median, scene  # noqa: E402

from curiosity.cli.local import LocalService
from curiosity.service.api.app import create_app
from curiosity.service.config import Settings
from curiosity.service.storage.db import upgrade

ROUTES = ("healthz", "stats", "ingest")


BOUNDARY = "benchlatency"


def grasp_body(png: bytes) -> bytes:
    """A multipart POST /interactions body: a new grasp record (its own id) and its image."""
    record = {
        "id": str(uuid.uuid4()),
        "kind": "grasp",
        "robot_id": "bench",
        "object_id": "obj-1",
        "captured_at": "2026-01-01T00:00:00Z",
        "meta": {},
        "grasp": {"u": 112, "v": 112, "theta_deg": 30.0, "success": True},
    }
    return (
        (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="record"\r\n'
            f"Content-Type: application/json\r\n\r\n{json.dumps(record)}\r\n--{BOUNDARY}\r\n"
            'Content-Disposition: form-data; name="image"; filename="i.png"\r\n'
            f"Content-Type: image/png\r\n\r\n"
        ).encode()
        + png
        + f"\r\n--{BOUNDARY}--\r\n".encode()
    )


def request(route: str, png: bytes) -> tuple[str, str, list[tuple[bytes, bytes]], bytes]:
    """(method, path, headers, body) of one request to `route`."""
    headers = [(b"host", b"127.0.0.1"), (b"authorization", f"Bearer {AUTH_KEY}".encode())]
    if route == "ingest":
        body = grasp_body(png)
        return (
            "POST",
            "/interactions",
            headers
            + [
                (b"content-type", f"multipart/form-data; boundary={BOUNDARY}".encode()),
                (b"content-length", str(len(body)).encode()),
            ],
            body,
        )
    return "GET", {"healthz": "/healthz", "stats": "/stats"}[route], headers, b""


def quantiles(times: list[float]) -> dict:
    ms = np.array(times) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


# Both sides are lean, so that the figures are the service's: over the wire a client that writes
# ready bytes and reads the answer by its length (no HTTP library's own cost); in-process the ASGI
# app called with a ready scope.


async def over_wire(port: int, route: str, png: bytes, n: int) -> dict:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    times = []
    try:
        for i in range(n + 5):
            method, path, headers, body = request(route, png)
            raw = f"{method} {path} HTTP/1.1\r\n".encode() + b"".join(
                k + b": " + v + b"\r\n" for k, v in headers
            )
            raw += b"\r\n" + body
            t0 = time.perf_counter()
            writer.write(raw)
            head = await reader.readuntil(b"\r\n\r\n")
            length = next(
                int(line.split(b":", 1)[1])
                for line in head.split(b"\r\n")
                if line.lower().startswith(b"content-length:")
            )
            await reader.readexactly(length)
            if i >= 5:  # the first few warm the connection and the route
                times.append(time.perf_counter() - t0)
            if not head.startswith((b"HTTP/1.1 200", b"HTTP/1.1 201")):
                raise RuntimeError(f"{method} {path}: {head[:60]!r}")
    finally:
        writer.close()
    return quantiles(times)


def httpx_wire(url: str, route: str, png: bytes, n: int) -> dict:
    """A user's client: httpx, one keep-alive connection."""
    with httpx.Client(base_url=url, timeout=30) as client:
        return quantiles(_httpx_times(lambda *a, **k: client.request(*a, **k), route, png, n))


async def httpx_in_process(app, route: str, png: bytes, n: int) -> dict:
    """The same client on httpx's ASGI transport: the client's own cost on both sides alike."""
    async with httpx.AsyncClient(
        transport=httpx.ASGITransport(app=app), base_url="http://app"
    ) as client:
        times = []
        for i in range(n + 5):
            method, path, headers, body = request(route, png)
            t0 = time.perf_counter()
            r = await client.request(
                method, path, headers=[(k.decode(), v.decode()) for k, v in headers], content=body
            )
            if i >= 5:
                times.append(time.perf_counter() - t0)
            r.raise_for_status()
        return quantiles(times)


def _httpx_times(call, route: str, png: bytes, n: int) -> list[float]:
    times = []
    for i in range(n + 5):
        method, path, headers, body = request(route, png)
        t0 = time.perf_counter()
        r = call(method, path, headers=[(k.decode(), v.decode()) for k, v in headers], content=body)
        if i >= 5:
            times.append(time.perf_counter() - t0)
        r.raise_for_status()
    return times


async def asgi_call(app, method: str, path: str, headers: list, body: bytes) -> int:
    """One request straight into the ASGI app; its status."""
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": headers,
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
    }
    sent, status = [False], []

    async def receive():
        if sent[0]:
            await asyncio.sleep(3600)  # no disconnect while the answer is written
        sent[0] = True
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message):
        if message["type"] == "http.response.start":
            status.append(message["status"])

    await app(scope, receive, send)
    return status[0]


async def in_process(app, route: str, png: bytes, n: int) -> dict:
    times = []
    for i in range(n + 5):
        method, path, headers, body = request(route, png)
        t0 = time.perf_counter()
        status = await asgi_call(app, method, path, headers, body)
        if i >= 5:
            times.append(time.perf_counter() - t0)
        if status not in (200, 201):
            raise RuntimeError(f"{method} {path}: {status}")
    return quantiles(times)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--requests", type=int, default=200, help="per route per round")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    png = encode_png(scene(0))
    runs: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        srv = LocalService(
            Path(tmp) / "wire", env={"CURIOSITY_START_WORKER": "false"}, admin_key=AUTH_KEY
        ).start()
        # through the environment: the app's store processes read their settings from it
        os.environ.update(
            {
                "CURIOSITY_DATA_DIR": str(Path(tmp) / "inproc"),
                "CURIOSITY_ADMIN_KEY": AUTH_KEY,
                "CURIOSITY_START_WORKER": "false",
            }
        )
        settings = Settings()
        settings.data_dir.mkdir()
        upgrade(settings.resolved_database_url())
        app = create_app(settings)
        loop = (
            asyncio.new_event_loop()
        )  # one loop for the app's life: its store pool's futures live on it
        try:
            for _ in range(a.rounds):
                for route in ROUTES:
                    runs.setdefault(f"{route}_wire", []).append(
                        asyncio.run(over_wire(srv.port, route, png, a.requests))
                    )
                    runs.setdefault(f"{route}_inproc", []).append(
                        loop.run_until_complete(in_process(app, route, png, a.requests))
                    )
                    runs.setdefault(f"{route}_httpx_wire", []).append(
                        httpx_wire(srv.url, route, png, a.requests)
                    )
                    runs.setdefault(f"{route}_httpx_inproc", []).append(
                        loop.run_until_complete(httpx_in_process(app, route, png, a.requests))
                    )
        finally:
            loop.close()
            app.state.store.close()
            app.state.db.dispose()
            srv.stop()
    fig = {k: {m: median([x[m] for x in v]) for m in v[0]} for k, v in runs.items()}
    ratios = {
        f"{route}_wire_vs_inproc_p50": fig[f"{route}_httpx_wire"]["p50_ms"]
        / fig[f"{route}_httpx_inproc"]["p50_ms"]
        for route in ROUTES
    }
    rows = [
        [
            route,
            round(fig[f"{route}_httpx_wire"]["p50_ms"], 2),
            round(fig[f"{route}_httpx_wire"]["p99_ms"], 2),
            round(fig[f"{route}_httpx_inproc"]["p50_ms"], 2),
            round(ratios[f"{route}_wire_vs_inproc_p50"], 2),
            round(fig[f"{route}_wire"]["p50_ms"], 3),
            round(fig[f"{route}_inproc"]["p50_ms"], 3),
        ]
        for route in ROUTES
    ]
    print(
        fmt_table(
            [
                "route",
                "httpx: wire p50 ms",
                "wire p99 ms",
                "in-process p50 ms",
                "wire / in-process",
                "lean: wire p50 ms",
                "in-process p50 ms",
            ],
            rows,
        )
    )
    emit(
        {
            "bench": "latency",
            "requests": a.requests,
            "rounds": a.rounds,
            "ms": {k: {m: round(x, 3) for m, x in v.items()} for k, v in fig.items()},
            "ratios": {k: round(v, 3) for k, v in ratios.items()},
            "targets_met": {
                "healthz_wire_le_2x_inproc": ratios["healthz_wire_vs_inproc_p50"] <= 2.0
            },
        }
    )


if __name__ == "__main__":
    main()
