"""The dense grasp map against the patch-by-patch loop at the same positions, on a 640x480 image.

Per preset and grasp head (`--heads`: `bins`, the paper's 18-bin head; `turned`: 18 turned passes,
exact at bin 0 only, curiosity.workers.network.CuriousNet.grasp_map; `symmetric`: that head asked as
the mean over the jaws' four symmetries, 72 passes, the cpu preset's): a randomly initialised
network (curiosity.workers.network.build_model) exported and verified by
curiosity.workers.export.export_models (the path every training job takes). Dense: the service's
Engine.graspmap (resize to network scale, normalize, one grasp.onnx run, the top grasps).
Patch loop: the same image normalized once, the patch at every map position cropped and run in
batches of `--patch-batch` (as a fair loop would), once with ONNX Runtime (grasp.onnx on
patch-sized inputs: a 1x1 map each) and once with torch eager (the network's own map of each patch).
The speedup is against the faster loop. Phases alternate over `--rounds`; medians count.

    python bench/graspmap.py                     # cpu preset (stride 16 px)
    python bench/graspmap.py --presets cpu,paper # also the paper preset (stride 32 px)
    python bench/graspmap.py --heads bins,symmetric --dense-only symmetric  # what make bench runs
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort
import torch
from common import emit, fmt_table, median, scene  # noqa: E402  (puts the repo on sys.path)

from curiosity.service import preprocess
from curiosity.service.config import Settings
from curiosity.service.jobs.presets import make_config
from curiosity.service.serving.onnx_engine import Engine
from curiosity.workers.export import export_models
from curiosity.workers.network import build_model


def timed(fn, min_s: float, min_calls: int = 2, warm: bool = True) -> tuple[float, object]:
    """Median seconds per call over at least `min_calls` calls and about `min_s` seconds."""
    out = fn() if warm else None
    times, t_start = [], time.perf_counter()
    while len(times) < min_calls or time.perf_counter() - t_start < min_s:
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return median(times), out


HEADS = {
    "bins": {"grasp_angles": "bins", "grasp_symmetric": False},
    "turned": {"grasp_angles": "turned", "grasp_symmetric": False},
    "symmetric": {"grasp_angles": "turned", "grasp_symmetric": True},
}


def run_preset(preset: str, head: str, a, settings: Settings) -> dict:
    cfg = make_config(preset, **HEADS[head])
    angles = cfg.grasp_angles
    model = build_model(cfg, seed=a.seed).eval()
    t0 = time.perf_counter()
    files, verification = export_models(model, cfg, {"model_id": f"bench-{preset}"})
    export_s = time.perf_counter() - t0
    engine = Engine.from_bytes(
        f"bench-{preset}", files["embed.onnx"], files["grasp.onnx"], settings.onnx_threads
    )
    S, patch_px = cfg.input_size, cfg.grasp_patch_px
    st = int(engine.meta.stride)
    rgb = scene(a.seed, a.width, a.height)
    scale = S / patch_px
    net = preprocess.resize(
        rgb, (round(a.width * scale), round(a.height * scale))
    )  # as Engine.graspmap does
    x = preprocess.normalize(net)
    H, W = (x.shape[1] - S) // st + 1, (x.shape[2] - S) // st + 1
    positions = [(i, j) for i in range(H) for j in range(W)]
    sess, in_name = engine.grasp_session, engine.grasp_session.get_inputs()[0].name

    def dense():
        return engine.graspmap(rgb)["probabilities"]

    def patch_batches():
        for s in range(0, len(positions), a.patch_batch):
            chunk = positions[s : s + a.patch_batch]
            yield np.stack([x[:, st * i : st * i + S, st * j : st * j + S] for i, j in chunk])

    every = (
        {"bins": np.arange(18)} if angles == "turned" else {}
    )  # a turned head is asked which bins

    def loop_ort():
        out = np.concatenate(
            [sess.run(None, {in_name: p, **every})[0][:, :, 0, 0] for p in patch_batches()]
        )  # (P, 18)
        return out.reshape(H, W, 18).transpose(2, 0, 1)

    def loop_torch():
        with torch.inference_mode():
            out = np.concatenate(
                [model.grasp_map(torch.from_numpy(p))[:, :, 0, 0].numpy() for p in patch_batches()]
            )
        return out.reshape(H, W, 18).transpose(2, 0, 1)

    def dense_torch():
        with torch.inference_mode():
            return model.grasp_map(torch.from_numpy(x[None]))[0].numpy()

    phases = {
        "dense_ort": dense,
        "loop_ort": loop_ort,
        "loop_torch": loop_torch,
        "dense_torch": dense_torch,
    }
    outs = {}
    loops = head not in a.dense_only.split(",")
    # its loops run 18 turned passes a patch: once each, for the figures, untimed
    if angles == "turned":
        outs = {"loop_ort": loop_ort(), "loop_torch": loop_torch()} if loops else {}
        phases = {k: v for k, v in phases.items() if k.startswith("dense")}
    if not loops:
        phases = {"dense_ort": dense}
    times: dict[str, list[float]] = {k: [] for k in phases}
    for r in range(a.rounds):
        for k, fn in phases.items():
            t, outs[k] = timed(fn, a.min_seconds, warm=r == 0)
            times[k].append(t)
            time.sleep(0.3)  # the previous runtime's spinning threads go idle
    t = {k: median(v) for k, v in times.items()}
    dense_map = outs["dense_ort"]
    assert dense_map.shape == (18, H, W), (dense_map.shape, H, W)
    # a turned head's map is exact at bin 0; its other bins are read between cells
    # (curiosity.workers.network)
    exact = slice(None) if angles == "bins" else slice(0, 1)
    diff = {
        f"dense_vs_{k}": float(np.abs(dense_map - outs[k])[exact].max()) if k in outs else None
        for k in ("loop_ort", "loop_torch", "dense_torch")
    }
    between = (
        float(np.abs(dense_map - outs["loop_ort"])[1:].mean())
        if angles == "turned" and loops
        else 0.0
    )
    speedup = (
        min(t["loop_ort"], t["loop_torch"]) / t["dense_ort"] if angles == "bins" and loops else None
    )
    worst = max((d for d in diff.values() if d is not None), default=0.0)
    return {
        "preset": preset,
        "head": head,
        "grasp_angles": angles,
        "grasp_symmetric": cfg.grasp_symmetric,
        "input_size": S,
        "stride_px": st,
        "image": [a.width, a.height],
        "map_shape": [18, H, W],
        "patches": len(positions),
        "patch_batch": a.patch_batch,
        "export_s": round(export_s, 1),
        "export_verification": verification,
        "ms": {
            k: round(t[k] * 1e3, 2) if k in t else None
            for k in ("dense_ort", "loop_ort", "loop_torch", "dense_torch")
        },
        "max_abs_diff": diff,
        "turned_bins_mean_abs_diff": between,
        "speedup_vs_best_loop": speedup and round(speedup, 2),
        **(
            {
                "speedup_vs_loop_ort": round(t["loop_ort"] / t["dense_ort"], 2),
                "speedup_vs_loop_torch": round(t["loop_torch"] / t["dense_ort"], 2),
            }
            if speedup
            else {}
        ),
        "targets_met": {
            **({"equal_within_1e-4": worst <= 1e-4} if loops else {}),
            **({"speedup_ge_10x": speedup >= 10} if speedup else {}),
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--presets", default="cpu")
    ap.add_argument(
        "--heads", default="bins,turned,symmetric", help="grasp heads (HEADS) per preset"
    )
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--patch-batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--min-seconds", type=float, default=1.0, help="per phase per round")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--dense-only",
        default="",
        help="heads timed on their dense map alone, without the patch loops "
        "(a head asked four ways takes minutes a loop)",
    )
    a = ap.parse_args()
    settings = Settings()
    results = []
    for preset in a.presets.split(","):
        for head in a.heads.split(","):
            r = run_preset(preset, head, a, settings)
            results.append(r)
            print(
                f"# {preset} {head}: dense {r['ms']['dense_ort']} ms, speedup "
                f"{r['speedup_vs_best_loop']}x",
                flush=True,
            )
    rows = [
        [
            r["preset"],
            r["head"],
            r["stride_px"],
            "x".join(map(str, r["map_shape"][1:])),
            r["patches"],
            r["ms"]["dense_ort"],
            *(
                "-" if v is None else v
                for v in (
                    r["ms"]["loop_ort"],
                    r["ms"]["loop_torch"],
                    r["ms"]["dense_torch"],
                    r["speedup_vs_best_loop"],
                )
            ),
            f"{max(d for d in r['max_abs_diff'].values() if d is not None):.2e}"
            if r["targets_met"]
            else "-",
            f"{r['turned_bins_mean_abs_diff']:.3f}"
            if r["grasp_angles"] == "turned" and r["targets_met"]
            else "-",
        ]
        for r in results
    ]
    print(
        fmt_table(
            [
                "preset",
                "head",
                "stride",
                "map",
                "patches",
                "dense ORT ms",
                "loop ORT ms",
                "loop torch ms",
                "dense torch ms",
                "speedup",
                "max |diff| (exact bins)",
                "mean |diff| (bins 1-17)",
            ],
            rows,
        )
    )
    by = {(r["preset"], r["head"]): r["ms"]["dense_ort"] for r in results}
    ratios = {}
    for preset in a.presets.split(","):
        for head in ("turned", "symmetric"):
            if (preset, "bins") in by and (preset, head) in by:
                ratios[f"{preset}_{head}_vs_bins"] = round(by[preset, head] / by[preset, "bins"], 2)
                print(
                    f"{preset}: the {head} head's dense map takes "
                    f"{ratios[f'{preset}_{head}_vs_bins']:.1f}x the 18-bin head's"
                )
        if (preset, "turned") in by and (preset, "symmetric") in by:
            ratios[f"{preset}_symmetric_vs_turned"] = round(
                by[preset, "symmetric"] / by[preset, "turned"], 2
            )
            print(
                f"{preset}: asked four ways, the turned head's map takes "
                f"{ratios[f'{preset}_symmetric_vs_turned']:.1f}x"
            )
    emit(
        {
            "bench": "graspmap",
            "ort": ort.__version__,
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "onnx_threads": settings.onnx_threads,
            "results": results,
            "ratios": ratios,
            "targets_met": all(all(r["targets_met"].values()) for r in results),
        }
    )


if __name__ == "__main__":
    main()
