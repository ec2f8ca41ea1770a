"""The served grasp map: the distilled 18-bin student (one pass) against its teacher, the turned
head asked four ways (72 passes), from the same training run.

    # a small setting: minutes
    python bench/grasp_distill.py --quick
    # the cpu preset's stage 1 and distillation
    python bench/grasp_distill.py --seeds 0,1,2 --cache DIR

Per seed: stage 1 of the preset on the simulated robot's random-angle grasps (grasp only, as
bench/grasp_angles.py trains), then the preset's distillation stage
(TrainConfig.grasp_distill_steps, curiosity.workers.train); wall time of each. Both heads are then
scored on the same held-out objects (never trained on):
- AUC: fresh random-angle grasp episodes on held-out objects (bench/representation.py grasp_sets),
  each head's p at the executed angle.
- Best angle / random angle: each held-out object grasped at all 18 angle bins from one pose and
  point (bench/grasp_angles.py angle_set): the success rate at the head's argmax over the mean over
  the 18.
- Agreement of the two 18-angle answers on those patches (mean |p_student - p_teacher|, the best
  angle equal).
Differences are student minus teacher, paired: 95% bootstrap intervals resampling objects, the
seeds averaged within each resample. Latency: both exported by curiosity.workers.export (the
teacher with `grasp_distill_steps=0`, as a model trained without distillation serves), answered by
the service's Engine.graspmap on a 640x480 image, alternating, medians; the ratio is the four-way
head's time over the student's. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import emit, fmt_table, median, scene  # noqa: E402  (puts the repo on sys.path)

from curiosity.service import preprocess  # noqa: E402
from curiosity.service.config import Settings  # noqa: E402
from curiosity.service.jobs.presets import make_config  # noqa: E402
from curiosity.service.serving.onnx_engine import Engine  # noqa: E402

QUICK = {
    "grasps": 200,
    "stage1_iters": 60,
    "grasp_distill_steps": 60,
    "grasp_set": 120,
    "objects": 40,
}
FULL = {
    "grasps": 600,
    "stage1_iters": None,
    "grasp_distill_steps": None,
    "grasp_set": 300,
    "objects": 100,
}  # None: the preset's
BOOT = 1000


def patches_of(images: np.ndarray, cfg) -> np.ndarray:
    h, w = images.shape[1:3]
    return np.stack(
        [
            preprocess.crop_patch(im, w / 2, h / 2, cfg.grasp_patch_px, cfg.input_size)
            for im in images
        ]
    )


def auc(p: np.ndarray, y: np.ndarray) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else float("nan")


def object_draws(objects: np.ndarray, boot: int, seed: int = 0):
    members = [np.flatnonzero(objects == o) for o in np.unique(objects)]
    rng = np.random.default_rng(seed)
    for _ in range(boot):
        yield np.concatenate([members[j] for j in rng.integers(0, len(members), len(members))])


def interval(draws: list[float]) -> list[float]:
    d = np.asarray(draws, float)
    d = d[~np.isnan(d)]
    return [float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))]


def latency(model, cfg, a, settings: Settings) -> dict:
    """ms of Engine.graspmap on one 640x480 image: the four-way teacher and
    the distilled student."""
    from curiosity.workers.export import export_models

    engines = {}
    for name, c in (("teacher", cfg.replace(grasp_distill_steps=0)), ("student", cfg)):
        files, _ = export_models(model, c, {"model_id": f"bench-{name}"})
        engines[name] = Engine.from_bytes(
            f"bench-{name}", files["embed.onnx"], files["grasp.onnx"], settings.onnx_threads
        )
    rgb = scene(a.seed_image, a.width, a.height)
    times: dict[str, list[float]] = {k: [] for k in engines}
    maps = {}
    for k, e in engines.items():
        maps[k] = e.graspmap(rgb)["probabilities"]  # warm
    for _ in range(a.rounds):
        for k, e in engines.items():
            for _ in range(1 if k == "teacher" else 5):
                t0 = time.perf_counter()
                e.graspmap(rgb)
                times[k].append(time.perf_counter() - t0)
            time.sleep(0.3)
    ms = {k: round(median(v) * 1e3, 1) for k, v in times.items()}
    return {
        "ms": ms,
        "ratio": round(ms["teacher"] / ms["student"], 1),
        "map_shape": list(maps["student"].shape),
        "passes": {"teacher": 72, "student": 1},
        "dense_map_mean_abs_diff": float(np.abs(maps["student"] - maps["teacher"]).mean()),
        "student_meta": engines["student"].meta.grasp_distilled,
    }


def main() -> None:
    from bench.grasp_angles import angle_set
    from bench.representation import collect, grasp_sets
    from curiosity.workers.data.store import training_data
    from curiosity.workers.evaluate import grasp_probabilities
    from curiosity.workers.train import train

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help=f"the small setting {QUICK}")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--grasps", type=int, default=None)
    ap.add_argument("--stage1-iters", type=int, default=None)
    ap.add_argument(
        "--distill-steps",
        type=int,
        default=None,
        help="grasp_distill_steps (default: the preset's)",
    )
    ap.add_argument("--grasp-set", type=int, default=None, help="held-out random-angle episodes")
    ap.add_argument(
        "--objects", type=int, default=None, help="held-out objects grasped at all 18 bins"
    )
    ap.add_argument("--workers", type=int, default=2, help="simulator processes")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed-image", type=int, default=0)
    a = ap.parse_args()
    base = QUICK if a.quick else FULL
    grasps = a.grasps or base["grasps"]
    stage1 = a.stage1_iters or base["stage1_iters"]
    steps = a.distill_steps if a.distill_steps is not None else base["grasp_distill_steps"]
    n_set, n_objects = a.grasp_set or base["grasp_set"], a.objects or base["objects"]
    settings = Settings()
    t_all = time.perf_counter()

    rows, blobs = collect({"grasp": grasps}, 0, a.workers, a.cache)
    gset = grasp_sets(n_set, 99, a.workers, a.cache)["held_out"]
    aset = angle_set("held_out", n_objects, 99, a.workers, a.cache)
    print(
        f"data ready: {grasps} grasps, {len(gset['success'])} held-out episodes, "
        f"{len(aset['success'])} held-out objects x 18 angles "
        f"({time.perf_counter() - t_all:.0f} s)",
        flush=True,
    )

    per_seed, runs = [], []
    lat = None
    for seed in (int(s) for s in a.seeds.split(",")):
        cfg = make_config(
            a.preset,
            tasks=["grasp"],
            stage2_cycles=0,
            seed=seed,
            stage1_iters=stage1,
            grasp_distill_steps=steps,
        )
        data = training_data(rows, blobs, cfg)[0]
        stage_s: dict[int, float] = {}
        clock = [time.perf_counter()]

        def on_progress(info, stage_s=stage_s, clock=clock):
            now = time.perf_counter()
            stage_s[info["stage"]] = stage_s.get(info["stage"], 0.0) + now - clock[0]
            clock[0] = now

        res = train(data, cfg, on_progress=on_progress)
        model = res.model
        t0 = time.perf_counter()
        g_patches, a_patches = patches_of(gset["images"], cfg), patches_of(aset["images"], cfg)
        scores = {}
        for head, student in (("teacher", False), ("student", True)):
            scores[head] = {
                "grasp_p": grasp_probabilities(model, g_patches, gset["bins"], student=student),
                "angle_p": grasp_probabilities(model, a_patches, student=student),
            }
        score_s = time.perf_counter() - t0
        if lat is None:
            lat = latency(model, res.config, a, settings)
        per_seed.append(scores)
        runs.append(
            {
                "seed": seed,
                "stage1_s": round(stage_s.get(1, 0.0), 1),
                "distill_s": round(stage_s.get(3, 0.0), 1),
                "score_s": round(score_s, 1),
                "distill_loss_last": res.history[-1]["losses"].get("distill"),
                "teacher_auc": auc(scores["teacher"]["grasp_p"], gset["success"]),
                "student_auc": auc(scores["student"]["grasp_p"], gset["success"]),
            }
        )
        print(
            f"seed {seed}: stage 1 {runs[-1]['stage1_s']} s, distillation "
            f"{runs[-1]['distill_s']} s, AUC teacher {runs[-1]['teacher_auc']:.3f} student "
            f"{runs[-1]['student_auc']:.3f}",
            flush=True,
        )

    # figures over seeds, and paired intervals resampling objects (seeds averaged within a resample)
    y, succ = gset["success"].astype(bool), aset["success"].astype(float)
    rows_a = np.arange(len(succ))

    def aucs(idx):
        return {
            h: float(np.mean([auc(s[h]["grasp_p"][idx], y[idx]) for s in per_seed]))
            for h in ("teacher", "student")
        }

    def best_ratio(idx):
        random = succ[idx].mean()
        return {
            h: float(
                np.mean(
                    [
                        succ[idx][rows_a[: len(idx)], s[h]["angle_p"][idx].argmax(1)].mean()
                        for s in per_seed
                    ]
                )
            )
            / max(random, 1e-9)
            for h in ("teacher", "student")
        }

    point_auc, point_best = aucs(np.arange(len(y))), best_ratio(np.arange(len(succ)))
    auc_d, best_d = [], []
    for idx in object_draws(gset["objects"], BOOT):
        v = aucs(idx)
        auc_d.append(v["student"] - v["teacher"])
    for idx in object_draws(aset["objects"], BOOT):
        v = best_ratio(idx)
        best_d.append(v["student"] - v["teacher"])
    agree_abs = float(
        np.mean(
            [np.abs(s["student"]["angle_p"] - s["teacher"]["angle_p"]).mean() for s in per_seed]
        )
    )
    agree_best = float(
        np.mean(
            [
                (s["student"]["angle_p"].argmax(1) == s["teacher"]["angle_p"].argmax(1)).mean()
                for s in per_seed
            ]
        )
    )
    figures = {
        "auc": {
            **point_auc,
            "diff": point_auc["student"] - point_auc["teacher"],
            "interval": interval(auc_d),
        },
        "best_vs_random": {
            **point_best,
            "diff": point_best["student"] - point_best["teacher"],
            "interval": interval(best_d),
        },
        "angle_set_mean_abs_diff": agree_abs,
        "angle_set_best_angle_same": agree_best,
    }
    wall = time.perf_counter() - t_all
    table = [
        [
            "held-out AUC",
            f"{point_auc['teacher']:.3f}",
            f"{point_auc['student']:.3f}",
            f"{figures['auc']['diff']:+.3f} [{figures['auc']['interval'][0]:+.3f}, "
            f"{figures['auc']['interval'][1]:+.3f}]",
        ],
        [
            "best / random angle",
            f"{point_best['teacher']:.3f}x",
            f"{point_best['student']:.3f}x",
            f"{figures['best_vs_random']['diff']:+.3f} "
            f"[{figures['best_vs_random']['interval'][0]:+.3f}, "
            f"{figures['best_vs_random']['interval'][1]:+.3f}]",
        ],
        [
            f"graspmap {a.width}x{a.height} ms",
            lat["ms"]["teacher"],
            lat["ms"]["student"],
            f"{lat['ratio']}x faster",
        ],
    ]
    print(
        fmt_table(
            [
                "",
                "teacher (turned, four ways)",
                "student (distilled, 18 bins)",
                "student - teacher [95%]",
            ],
            table,
        )
    )
    print(
        f"angle sets: mean |p_student - p_teacher| {agree_abs:.3f}, same best angle "
        f"{agree_best:.0%}; {len(per_seed)} seed(s), wall {wall:.0f} s"
    )
    targets = {
        "student_le_500ms": lat["ms"]["student"] <= 500,
        "auc_not_below_by_0.01": figures["auc"]["interval"][0] >= -0.01,
        "best_angle_not_below_by_0.05": figures["best_vs_random"]["interval"][0] >= -0.05,
    }
    emit(
        {
            "bench": "grasp_distill",
            "preset": a.preset,
            "quick": a.quick,
            "grasps": grasps,
            "stage1_iters": stage1,
            "grasp_distill_steps": res.config.grasp_distill_steps,
            "seeds": [r["seed"] for r in runs],
            "held_out_episodes": int(len(y)),
            "held_out_objects": int(len(succ)),
            "latency": lat,
            "figures": figures,
            "runs": runs,
            "torch_threads": torch.get_num_threads(),
            "onnx_threads": settings.onnx_threads,
            "wall_s": round(wall, 1),
            "targets_met": targets,
        }
    )


if __name__ == "__main__":
    main()
