"""The network's own speed on CPU: a training step of the whole model (the four tasks' forward and
backward, one batch each, as a stage-2 cycle does) with what workers/network.py does now against
torch's plain building blocks, in one run: `torch` is nn.LocalResponseNorm (pad, avg_pool3d, pow)
with contiguous weights, `band` our LRN (a 1x1 convolution by a banded matrix, its gradient by
hand) with contiguous weights, `ours` the band LRN with channels-last weights (build_model).
Variants alternate, so load from other users of the machine hits all of them; the median counts.
Last line: one JSON object.

    python bench/network.py [--preset cpu] [--batch 32] [--repeats 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curiosity.service.jobs.presets import make_config  # noqa: E402
from curiosity.workers import network  # noqa: E402
from curiosity.workers.network import build_model  # noqa: E402


def torch_lrn(self, x):
    return F.local_response_norm(x, self.size, self.alpha, self.beta, self.k)


def cycle(model, cfg, batch: int) -> None:
    """Forward and backward of each task once (the losses' shapes, not their
    values, matter here)."""
    side = cfg.input_size
    x, x2 = torch.randn(batch, 3, side, side), torch.randn(batch, 3, side, side)
    model.zero_grad(set_to_none=True)
    for task, args in (("grasp", (x,)), ("push", (x, x2)), ("poke", (x,)), ("identity", (x,))):
        out = model(*args, task=task) if task != "identity" else model(x)
        out[task if task != "identity" else "fc7"].float().square().mean().backward()


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=2, help="cycles timed per repeat")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = make_config(a.preset)
    ours_lrn = network.LRN.forward
    variants = {
        "torch": (torch_lrn, torch.contiguous_format),
        "band": (ours_lrn, torch.contiguous_format),
        "ours": (ours_lrn, torch.channels_last),
    }
    models = {
        name: build_model(cfg).train().to(memory_format=fmt) for name, (_, fmt) in variants.items()
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for r in range(a.repeats + 1):
            for name, (lrn, _) in variants.items():
                network.LRN.forward = lrn
                t = time.perf_counter()
                for _ in range(a.steps):
                    cycle(models[name], cfg, a.batch)
                if r:  # the first round warms up
                    times[name].append((time.perf_counter() - t) / a.steps)
    finally:
        network.LRN.forward = ours_lrn
    med = {name: statistics.median(v) for name, v in times.items()}
    images = a.batch * 5  # grasp 1, push 2, poke 1, identity 1
    print(
        f"{a.preset} preset, batch {a.batch}, {a.threads} threads, median of {a.repeats} x "
        f"{a.steps} cycles"
    )
    print(f"{'variant':8} {'cycle s':>8} {'img/s':>7} {'vs torch':>9}")
    for name, s in med.items():
        print(f"{name:8} {s:8.3f} {images / s:7.1f} {med['torch'] / s:8.2f}x")
    print(
        json.dumps(
            {
                "preset": a.preset,
                "batch": a.batch,
                "threads": a.threads,
                "cycle_s": {k: round(v, 4) for k, v in med.items()},
                "speedup_band": round(med["torch"] / med["band"], 3),
                "speedup_ours": round(med["torch"] / med["ours"], 3),
            }
        )
    )


if __name__ == "__main__":
    main()
