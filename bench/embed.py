"""/embed throughput against a bare ONNX Runtime session, and ONNX Runtime against torch eager.

One run, on this machine's cores (client and server share them, as they would on one box):
- a live `curiosity serve`; a tiny cpu-preset model trained through POST /jobs/train and served
  through POST /models/{id}/promote (the real path); its embed.onnx and checkpoint fetched back
  over GET /models/{id}/artifacts/{name}, so every side runs the same model file / weights;
- server: 1, 4 and 16 concurrent clients, each POSTing one PNG per request over a keep-alive
  connection (a minimal asyncio HTTP/1.1 client with pre-built bodies, so the client costs as
  little CPU as a client can; its CPU and the server process's CPU are measured);
- bare: one ONNX Runtime session in this process (the service's session options), on the same
  PNG bytes: decode + preprocess (the service's own functions) + run, one image per call and
  batched; and the run alone on ready inputs;
- torch eager: the same network (checkpoint.pt) on the same ready inputs, one image and batched.
Phases alternate over `--rounds`; each figure is the median over rounds (the machine is shared).

    python bench/embed.py [--seconds 4] [--rounds 2] [--size 224] [--batch 16]
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import psutil
from common import AUTH_KEY, ServedModel, emit, encode_png, fmt_table, median, scene  # noqa: E402

from curiosity.service.config import Settings
from curiosity.service.interactions.images import decode
from curiosity.service.serving.onnx_engine import Engine

BOUNDARY = "benchboundary7f3a"


def embed_request(png: bytes, key: str) -> bytes:
    body = (
        (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="image"; filename="i.png"\r\n'
            f"Content-Type: image/png\r\n\r\n"
        ).encode()
        + png
        + f"\r\n--{BOUNDARY}--\r\n".encode()
    )
    head = (
        f"POST /embed HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {key}\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    return head.encode() + body


async def _client(
    port: int, requests: list[bytes], offset: int, stop_at: float, counts: list, check: dict
) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    i = offset
    try:
        while time.perf_counter() < stop_at:
            writer.write(requests[i % len(requests)])
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head.split(b" ", 2)[1])
            length = next(
                int(line.split(b":", 1)[1])
                for line in head.split(b"\r\n")
                if line.lower().startswith(b"content-length:")
            )
            body = await reader.readexactly(length)
            if status != 200:
                raise RuntimeError(f"/embed answered {status}: {body[:300]!r}")
            if not check:
                check.update(json.loads(body))
            counts[0] += 1
            i += 1
    finally:
        writer.close()


def run_clients(
    port: int, server_pid: int, requests: list[bytes], clients: int, seconds: float
) -> dict:
    server = psutil.Process(server_pid)
    counts, check = [0], {}

    async def main():
        stop_at = time.perf_counter() + seconds
        await asyncio.gather(
            *(_client(port, requests, 7 * c, stop_at, counts, check) for c in range(clients))
        )

    s0, c0, t0 = sum(server.cpu_times()[:2]), time.process_time(), time.perf_counter()
    asyncio.run(main())
    wall, client_cpu, server_cpu = (
        time.perf_counter() - t0,
        time.process_time() - c0,
        sum(server.cpu_times()[:2]) - s0,
    )
    n = counts[0]
    return {
        "images_s": n / wall,
        "requests": n,
        "client_cpu_ms_per_image": 1e3 * client_cpu / n,
        "server_cpu_ms_per_image": 1e3 * server_cpu / n,
        "cpu_cores_used": (client_cpu + server_cpu) / wall,
        "dim": check.get("dim"),
    }


def timed(fn, items_per_call: int, seconds: float) -> dict:
    """Call fn repeatedly for about `seconds`; images/s and this process's CPU ms per image."""
    fn()  # warm
    n, c0, t0 = 0, time.process_time(), time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += items_per_call
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"images_s": n / wall, "cpu_ms_per_image": 1e3 * cpu / n}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=4.0, help="per phase per round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--size", type=int, default=224, help="side of the PNG images sent")
    ap.add_argument("--images", type=int, default=32, help="distinct images cycled through")
    ap.add_argument("--batch", type=int, default=16, help="batch of the batched bare/torch runs")
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument(
        "--key",
        choices=["infer", "admin"],
        default="infer",
        help="infer: a real infer-scoped key (looked up per request); admin: CURIOSITY_ADMIN_KEY",
    )
    a = ap.parse_args()
    concurrency = [int(c) for c in a.clients.split(",")]
    settings = Settings()
    pngs = [encode_png(scene(k, a.size)) for k in range(a.images)]

    import torch

    from curiosity.workers.train import load_model

    with tempfile.TemporaryDirectory(prefix="bench-embed-") as tmp, ServedModel(Path(tmp)) as sm:
        key = sm.create_key("infer") if a.key == "infer" else AUTH_KEY
        requests = [embed_request(p, key) for p in pngs]
        engine = Engine.from_bytes(
            sm.model_id, sm.files["embed.onnx"], sm.files["grasp.onnx"], settings.onnx_threads
        )
        sess = (
            engine.embed_session
        )  # the service's own session options (threads = settings.onnx_threads)
        name = sess.get_inputs()[0].name
        model, cfg, _ = load_model(sm.files["checkpoint.pt"])
        inputs = np.stack([engine.network_input(decode(p)) for p in pngs])
        B = a.batch
        batches = [inputs[i : i + B] for i in range(0, len(inputs) - B + 1, B)] or [inputs[:B]]
        with torch.inference_mode():
            ref = model(torch.from_numpy(inputs))["fc7"].numpy()
        parity = float(np.abs(sess.run(None, {name: inputs})[0] - ref).max())

        state = {"i": 0}

        def nxt():
            state["i"] += 1
            return state["i"]

        def bare_e2e_single():
            p = pngs[nxt() % len(pngs)]
            sess.run(None, {name: engine.network_input(decode(p))[None]})

        def bare_e2e_batched():
            k = nxt()
            chunk = [pngs[(k * B + j) % len(pngs)] for j in range(B)]
            sess.run(None, {name: np.stack([engine.network_input(decode(p)) for p in chunk])})

        def decode_only():
            engine.network_input(decode(pngs[nxt() % len(pngs)]))

        def ort_single():
            i = nxt() % len(inputs)
            sess.run(None, {name: inputs[i : i + 1]})

        def ort_batched():
            sess.run(None, {name: batches[nxt() % len(batches)]})

        def torch_single():
            i = nxt() % len(inputs)
            with torch.inference_mode():
                model(torch.from_numpy(inputs[i : i + 1]))

        def torch_batched():
            with torch.inference_mode():
                model(torch.from_numpy(batches[nxt() % len(batches)]))

        local = {
            "bare_e2e_single": (bare_e2e_single, 1),
            "bare_e2e_batched": (bare_e2e_batched, B),
            "decode_prepare": (decode_only, 1),
            "ort_single": (ort_single, 1),
            "ort_batched": (ort_batched, B),
            "torch_single": (torch_single, 1),
            "torch_batched": (torch_batched, B),
        }
        runs: dict[str, list[dict]] = {}
        for r in range(a.rounds):
            for key, (fn, per) in local.items():
                runs.setdefault(key, []).append(timed(fn, per, a.seconds))
                time.sleep(0.3)  # let the previous runtime's spinning threads go idle
            for c in concurrency:
                runs.setdefault(f"server_c{c}", []).append(
                    run_clients(sm.srv.port, sm.srv.proc.pid, requests, c, a.seconds)
                )
                time.sleep(0.3)
            print(
                f"# round {r + 1}/{a.rounds}: "
                + ", ".join(f"{k} {v[-1]['images_s']:.0f}/s" for k, v in runs.items()),
                flush=True,
            )
        setup_s = sm.setup_s

    fig = {k: {m: median([x[m] for x in v]) for m in v[0] if m != "dim"} for k, v in runs.items()}
    ips = {k: v["images_s"] for k, v in fig.items()}
    rows = []
    for k, v in fig.items():
        cpu = v.get("cpu_ms_per_image", v.get("server_cpu_ms_per_image"))
        rows.append(
            [
                k,
                round(v["images_s"], 1),
                round(v["images_s"] / ips["bare_e2e_single"], 3),
                round(cpu, 3),
                round(v.get("client_cpu_ms_per_image", 0.0), 3),
                round(v.get("cpu_cores_used", 0.0), 2),
            ]
        )
    print(
        fmt_table(
            [
                "phase",
                "images/s",
                "x bare single",
                "cpu ms/img (server|self)",
                "client cpu ms/img",
                "cores",
            ],
            rows,
        )
    )
    top = f"server_c{max(concurrency)}"
    ratios = {
        f"{top}_vs_bare_e2e_single": ips[top] / ips["bare_e2e_single"],
        f"{top}_vs_bare_e2e_batched": ips[top] / ips["bare_e2e_batched"],
        **{
            f"server_c{c}_vs_bare_e2e_single": ips[f"server_c{c}"] / ips["bare_e2e_single"]
            for c in concurrency
        },
        "ort_vs_torch_single": ips["ort_single"] / ips["torch_single"],
        "ort_vs_torch_batched": ips["ort_batched"] / ips["torch_batched"],
    }
    for k, v in ratios.items():
        print(f"{k}: {v:.3f}")
    emit(
        {
            "bench": "embed",
            "preset": cfg.preset,
            "input_size": cfg.input_size,
            "dim": runs[top][0]["dim"],
            "image_px": a.size,
            "batch": B,
            "key": a.key,
            "seconds": a.seconds,
            "rounds": a.rounds,
            "cores": psutil.cpu_count(),
            "onnx_threads": settings.onnx_threads,
            "embed_max_batch": settings.embed_max_batch,
            "embed_max_wait_ms": settings.embed_max_wait_ms,
            "torch_threads": torch.get_num_threads(),
            "ort": ort.__version__,
            "torch": torch.__version__,
            "ort_vs_torch_max_abs": parity,
            "setup_s": round(setup_s, 1),
            "phases": {k: {m: round(x, 4) for m, x in v.items()} for k, v in fig.items()},
            "ratios": {k: round(v, 3) for k, v in ratios.items()},
            "targets_met": {
                "server16_ge_0.9x_bare": ratios[f"{top}_vs_bare_e2e_single"] >= 0.9,
                "ort_ge_1.5x_torch": min(
                    ratios["ort_vs_torch_single"], ratios["ort_vs_torch_batched"]
                )
                >= 1.5,
            },
        }
    )


if __name__ == "__main__":
    main()
