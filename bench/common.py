"""Shared pieces of the inference benchmarks (bench/embed.py, graspmap.py, retrieve.py).

- timing helpers that report medians of alternating repeats (the machine is shared: other
  users' load hits baseline and candidate alike, so ratios measured in one run are what count);
- a live `curiosity serve` with a model trained through POST /jobs/train and served through
  POST /models/{id}/promote (the real path), and its artifacts fetched back over the API;
- the last line of every script: one JSON object of its figures (`emit`).
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

AUTH_KEY = "bench-admin-key"  # the server is started with it as its admin key
TINY_TRAIN = {
    "stage1_iters": 3,
    "stage2_cycles": 2,
    "batch_size": 4,
    "evaluate": False,
    "grasp_distill_steps": 2,
}


def scene(k: int, width: int = 224, height: int | None = None) -> np.ndarray:
    """A distinct tabletop-like RGB uint8 image: smooth background, a few objects, sensor noise."""
    height = height or width
    rng = np.random.default_rng(k)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack(
        [(x * 0.3 * 224 / width + 60), (y * 0.25 * 224 / height + 80), np.full_like(x, 120.0)], -1
    )
    for _ in range(max(1, width * height // 40_000)):
        cx, cy = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(max(6, width // 15), max(8, width // 6)))
        cv2.rectangle(
            img, (cx - r, cy - r // 2), (cx + r, cy + r // 2), rng.integers(0, 255, 3).tolist(), -1
        )
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def encode_png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def median(xs) -> float:
    return float(statistics.median(xs))


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB on Linux


def rss_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def emit(figures: dict) -> None:
    """The last line: one JSON object."""
    print(json.dumps(figures, sort_keys=False, default=float), flush=True)


def fmt_table(header: list[str], rows: list[list]) -> str:
    cells = [[str(h) for h in header]] + [
        [f"{c:.4g}" if isinstance(c, float) else str(c) for c in r] for r in rows
    ]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# --- a live server serving a promoted model --------------------------------------------------


def sample_records(n: int) -> list:
    """`n` valid records, the four kinds in turn, with small distinct images (robot SDK records)."""
    from curiosity.robot.records import KINDS, Grasp, Image, Poke, Push, Record

    def image(k: int) -> bytes:
        return encode_png(scene(k, 64))

    out = []
    for k in range(n):
        kind = KINDS[k % len(KINDS)]
        if kind == "grasp":
            images, body = [Image("image", image(k))], Grasp(32, 24, 30.0, True)
        elif kind == "push":
            images = [Image("image_before", image(k)), Image("image_after", image(k + 10_000))]
            body = Push(0.1, -0.05, 0.0, 0.0, 0.02)
        elif kind == "poke":
            images, body = (
                [Image("image", image(k))],
                Poke(((0.0, 0.1), (0.001, 2.1), (0.002, 4.1))),
            )
        else:
            images, body = [Image("view", image(k + j)) for j in range(3)], None
        out.append(Record(kind, "bench", images, body, object_id=f"obj-{k % 7:03d}"))
    return out


class ServedModel:
    """`curiosity serve` in a temporary data dir, seeded with a few records, a tiny model trained
    through the API and promoted; `files` holds its embed.onnx, grasp.onnx and checkpoint.pt as
    served by GET /models/{id}/artifacts/{name}."""

    def __init__(self, data_dir: Path, env: dict | None = None, train: dict | None = None):
        from curiosity.cli.local import LocalService

        self.srv = LocalService(
            Path(data_dir), {"CURIOSITY_MODEL_REFRESH_S": "0.5", **(env or {})}, admin_key=AUTH_KEY
        )
        self.train_body = {**TINY_TRAIN, **(train or {})}
        self.auth = {"Authorization": f"Bearer {AUTH_KEY}"}

    def __enter__(self) -> "ServedModel":
        import httpx

        from curiosity.robot.transports import RestTransport

        t0 = time.perf_counter()
        self.srv.start()
        self.client = httpx.Client(base_url=self.srv.url, timeout=120)
        rest = RestTransport(self.srv.url, AUTH_KEY)
        try:
            for k, rec in enumerate(sample_records(8)):
                assert rest.send(rec).status == "created", k
        finally:
            rest.close()
        job_id = self.client.post("/jobs/train", json=self.train_body, headers=self.auth).json()[
            "job_id"
        ]
        job = self._wait(job_id)
        if job["status"] != "succeeded":
            raise RuntimeError(f"training job failed: {job}")
        self.model_id = job["model_id"]
        r = self.client.post(f"/models/{self.model_id}/promote", headers=self.auth)
        r.raise_for_status()
        if r.json().get("index_job_id"):
            self._wait(r.json()["index_job_id"])
        deadline = time.monotonic() + 60
        probe = [("image", ("a.png", encode_png(scene(0, 64)), "image/png"))]
        while time.monotonic() < deadline:
            r = self.client.post("/embed", files=probe, headers=self.auth)
            if r.status_code == 200 and r.json()["model_id"] == self.model_id:
                break
            time.sleep(0.2)
        else:
            raise TimeoutError(f"the promoted model is not served: {r.text}")
        self.files = {
            name: self.client.get(
                f"/models/{self.model_id}/artifacts/{name}", headers=self.auth
            ).content
            for name in ("embed.onnx", "grasp.onnx", "checkpoint.pt")
        }
        self.setup_s = time.perf_counter() - t0
        return self

    def create_key(self, scopes: str = "infer") -> str:
        """A real API key (`curiosity keys create`), as a client application would hold."""
        import subprocess

        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "curiosity.cli",
                "keys",
                "create",
                "--scopes",
                scopes,
                "--name",
                "bench",
                "--data-dir",
                str(self.srv.data_dir),
            ],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, **self.srv.env},
            cwd=ROOT,
        )
        return out.stdout.strip().splitlines()[-1].strip()

    def _wait(self, job_id: str, timeout: float = 300) -> dict:
        from curiosity.cli.polling import wait_job

        return wait_job(self.client, job_id, timeout=timeout, interval=0.3, headers=self.auth)

    def __exit__(self, *exc) -> None:
        self.client.close()
        self.srv.stop()
