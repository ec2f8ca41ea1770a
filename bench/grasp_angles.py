"""Does the grasp head know which angle to grasp at? Every held-out object's episode at all 18 angle
bins, same pose and grasp point, against the head's 18 outputs for that one image.

    python bench/grasp_angles.py [--grasps 600] [--variants bins,turned] [--seeds 0,1,2]
        [--objects 150]
    # score saved checkpoints
    python bench/grasp_angles.py --models NAME=a.pt,b.pt,c.pt [--models ...]

The grasp image is taken before the jaws turn, so one image answers for all 18 angles; the physics
labels each. What is measured, per model (training: grasp only, stage 1 of the preset, on the
robot's random-angle grasps; bench/representation.py's cached records):

- AUC over every (object, angle) pair: the held-out AUC on a grid of angles instead of one random
  angle per episode.
- Angle AUC within objects: on each object with both outcomes among its angles, how often the head
  ranks a succeeding angle above a failing one (0.5 = no angle skill, whatever it knows about the
  object); the same for the footprint's narrowest direction as a geometric oracle.
- Best angle: the success rate at the head's argmax against a random angle's (the mean over the
  18 bins: the exact expectation, not one more draw) and against the oracle's angle.
- Modulation: how much the head's logits vary across bins within an image against how much their
  mean varies across images (near 0: the head scores the object, not the angle).
Variants: `bins`, the paper's head (a classifier per bin; patches turned by 10-degree steps with
their labels), and `turned`, one classifier for jaws along the patch's horizontal, asked about an
angle by turning the patch (TrainConfig.grasp_angles). `--models` scores checkpoints trained
elsewhere instead (bench/representation.py --save: the grasp head a full run ships), one name per
group of seeds; nothing is trained then.

Intervals: 95% bootstrap over objects; several seeds are averaged. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.representation import collect  # noqa: E402
from curiosity.service import preprocess  # noqa: E402
from curiosity.service.jobs.presets import ASKING_FIELDS, make_config  # noqa: E402

BINS = preprocess.ANGLE_BINS
SPLITS = (
    "validation",
    "held_out",
)  # choose on validation objects; held-out objects are only reported
VARIANTS = {  # grasp-only stage 1 of the preset, with these overrides
    "bins": {
        "grasp_angles": "bins",
        "grasp_turn_deg": 10,
    },  # the paper's 18-bin head, 10-degree turns
    "bins_quarter": {"grasp_angles": "bins", "grasp_turn_deg": 90},
    "turned": {"grasp_angles": "turned"},  # one classifier, the input turned to each angle
    "turned_long": {"grasp_angles": "turned", "stage1_iters": 1000},
}
_world = None


def _init() -> None:
    global _world
    from curiosity.robot.sim.world import World

    _world = World()


def _object_episodes(args: tuple[int, str, int]) -> tuple:
    """One object: the grasp image and the outcome at each bin's centre angle,
    same pose and point."""
    from curiosity.robot.sim.grasp import grasp
    from curiosity.robot.sim.objects import get_object

    i, object_id, seed = args
    spec = get_object(object_id)
    first = grasp(_world, spec, np.random.default_rng([seed, 3, i]), theta_deg=0.0)
    ok = [first.success] + [
        grasp(
            _world,
            spec,
            np.random.default_rng([seed, 3, i]),
            theta_deg=180.0 * b / BINS,
            render=False,
        ).success
        for b in range(1, BINS)
    ]
    return object_id, first.image, np.array(ok), first.narrowest_deg


def angle_set(split: str, n: int, seed: int, workers: int, cache: Path | None) -> dict:
    """n objects of a split ("validation": training-split objects held out of
    training; "held_out")."""
    path = cache / f"angleset-{split}-{seed}-{n}.pkl" if cache is not None else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    from curiosity.robot.sim.objects import eval_objects, train_objects
    from curiosity.workers.data.store import is_validation

    pool_ids = (
        [o for o in train_objects() if is_validation(o)]
        if split == "validation"
        else list(eval_objects())
    )
    objects = pool_ids[:n]
    with mp.get_context("spawn").Pool(workers, initializer=_init) as pool:
        eps = pool.map(_object_episodes, [(i, o, seed) for i, o in enumerate(objects)], chunksize=2)
    out = {
        "objects": np.array([e[0] for e in eps]),
        "images": np.stack([e[1] for e in eps]),
        "success": np.stack([e[2] for e in eps]),
        "narrowest": np.array([e[3] for e in eps]),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(out))
    return out


def head_logits(model, patches: np.ndarray) -> np.ndarray:
    """(N, 18) log-odds of success per angle bin
    (curiosity.workers.evaluate.grasp_probabilities)."""
    from curiosity.workers.evaluate import grasp_probabilities

    p = np.clip(grasp_probabilities(model, patches), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def angle_scores(logits: np.ndarray, success: np.ndarray, narrowest: np.ndarray) -> dict:
    """Per-object figures (see the module docstring); NaN where an object has one outcome only."""
    from sklearn.metrics import roc_auc_score

    centres = 180.0 * np.arange(BINS) / BINS
    oracle = np.cos(
        np.radians(2 * (centres[None] - narrowest[:, None]))
    )  # 1 at the narrowest direction
    n = len(logits)
    within, within_oracle = np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):
        if 0 < success[i].sum() < BINS:
            within[i] = roc_auc_score(success[i], logits[i])
            within_oracle[i] = roc_auc_score(success[i], oracle[i])
    return {
        "within": within,
        "within_oracle": within_oracle,
        "best": success[np.arange(n), logits.argmax(1)].astype(float),
        "oracle_best": success[np.arange(n), oracle.argmax(1)].astype(float),
        "random": success.mean(1),
    }


def boot(values: np.ndarray, n: int = 2000) -> tuple[float, float, float]:
    v = values[~np.isnan(values)]
    rng = np.random.default_rng(0)
    means = [v[rng.integers(0, len(v), len(v))].mean() for _ in range(n)]
    return float(v.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def ratio_interval(
    best: np.ndarray, random: np.ndarray, n: int = 2000
) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(n):
        i = rng.integers(0, len(best), len(best))
        draws.append(best[i].mean() / max(random[i].mean(), 1e-9))
    return (
        float(best.mean() / random.mean()),
        float(np.percentile(draws, 2.5)),
        float(np.percentile(draws, 97.5)),
    )


def main() -> None:
    from sklearn.metrics import roc_auc_score

    from curiosity.workers.data.store import training_data
    from curiosity.workers.train import load_model, train

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--variants", default="bins,turned")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        help=(
            "config override key=json for every variant (--models: how they are asked, "
            "grasp_symmetric=true)"
        ),
    )
    ap.add_argument("--grasps", type=int, default=600)
    ap.add_argument(
        "--objects", type=int, default=150, help="objects per split, each grasped at all 18 bins"
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument(
        "--save", type=Path, default=None, help="keep each trained model here (reused when present)"
    )
    ap.add_argument(
        "--models",
        action="append",
        default=[],
        help=(
            "NAME=ckpt.pt,ckpt.pt: score these checkpoints (one a seed) instead of "
            "training variants"
        ),
    )
    a = ap.parse_args()

    t0 = time.perf_counter()
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    if not a.models:
        rows, blobs = collect({"grasp": a.grasps}, 0, a.workers, a.cache)
    sets = {split: angle_set(split, a.objects, 99, a.workers, a.cache) for split in SPLITS}
    for split, aset in sets.items():
        succ = aset["success"]
        print(
            f"{split}: {len(succ)} objects x {BINS} angles, {succ.mean():.0%} succeed, "
            f"{np.mean((succ.sum(1) > 0) & (succ.sum(1) < BINS)):.0%} of objects have "
            "both outcomes",
            flush=True,
        )
    print(f"angle sets ready ({time.perf_counter() - t0:.0f} s)", flush=True)

    def trained(variant: str, seed: int):
        cfg = make_config(
            a.preset,
            **{
                **overrides,
                **VARIANTS[variant],
                "tasks": ["grasp"],
                "stage2_cycles": 0,
                "seed": seed,
            },
        )
        saved = a.save / f"{variant}-{seed}-{a.grasps}-{cfg.stage1_iters}.pt" if a.save else None
        if saved is not None and saved.exists():
            model = load_model(saved.read_bytes())[0]
            model.cfg = cfg  # asked as this run's config says (ASKING_FIELDS)
            return model, cfg
        res = train(training_data(rows, blobs, cfg)[0], cfg)
        if saved is not None:
            saved.parent.mkdir(parents=True, exist_ok=True)
            saved.write_bytes(res.checkpoint)
        return res.model, cfg

    if a.models:  # (name, seed index, loader)

        def reasked(
            path: Path,
        ):  # a saved model, asked as --set says (only ASKING_FIELDS can change)
            model, cfg = load_model(path.read_bytes())[:2]
            model.cfg = cfg.replace(**{k: v for k, v in overrides.items() if k in ASKING_FIELDS})
            return model, model.cfg

        jobs = [
            (name, i, lambda p=Path(p): reasked(p))
            for name, paths in (m.split("=", 1) for m in a.models)
            for i, p in enumerate(paths.split(","))
        ]
    else:
        jobs = [
            (v, int(s), lambda v=v, s=int(s): trained(v, s))
            for v in a.variants.split(",")
            for s in a.seeds.split(",")
        ]

    per_seed: dict[tuple, list] = {}  # (variant, split) -> one dict a seed
    for variant, seed, get in jobs:
        t = time.perf_counter()
        model, cfg = get()
        for split, aset in sets.items():
            h, w = aset["images"].shape[1:3]
            patches = np.stack(
                [
                    preprocess.crop_patch(im, w / 2, h / 2, cfg.grasp_patch_px, cfg.input_size)
                    for im in aset["images"]
                ]
            )
            logits, succ = head_logits(model, patches), aset["success"]
            spread = float(np.mean(logits.std(1)) / max(logits.mean(1).std(), 1e-9))
            per_seed.setdefault((variant, split), []).append(
                {
                    "auc": float(roc_auc_score(succ.ravel(), logits.ravel())),
                    "modulation": spread,
                    **angle_scores(logits, succ, aset["narrowest"]),
                }
            )
        print(f"{variant} seed {seed}: {time.perf_counter() - t:.0f} s", flush=True)

    table = []
    for (variant, split), runs in per_seed.items():
        within = np.mean(
            [r["within"] for r in runs], axis=0
        )  # NaN (one outcome) on the same objects every seed
        best = np.mean([r["best"] for r in runs], axis=0)
        table.append(
            {
                "variant": variant,
                "split": split,
                "auc": float(np.mean([r["auc"] for r in runs])),
                "within_angle_auc": boot(within),
                "best_vs_random": ratio_interval(best, runs[0]["random"]),
                "modulation": float(np.mean([r["modulation"] for r in runs])),
                "seeds": len(runs),
            }
        )
    oracle = {}
    for split, aset in sets.items():
        o = angle_scores(np.zeros_like(aset["success"], float), aset["success"], aset["narrowest"])
        oracle[split] = {
            "within_angle_auc": boot(o["within_oracle"]),
            "best_vs_random": ratio_interval(o["oracle_best"], o["random"]),
        }

    fmt = lambda t: f"{t[0]:.3f} [{t[1]:.3f}, {t[2]:.3f}]"  # noqa: E731
    for split in SPLITS:
        print(f"\n{split} objects ({len(sets[split]['success'])})")
        print(
            f"{'model':18} {'AUC (all angles)':>16} {'angle AUC within objects':>26} "
            f"{'best / random angle':>24} {'modulation':>10}"
        )
        for r in (r for r in table if r["split"] == split):
            print(
                f"{r['variant']:18} {r['auc']:>16.3f} {fmt(r['within_angle_auc']):>26} "
                f"{fmt(r['best_vs_random']):>24} {r['modulation']:>10.2f}"
            )
        print(
            f"{'narrowest oracle':18} {'-':>16} {fmt(oracle[split]['within_angle_auc']):>26} "
            f"{fmt(oracle[split]['best_vs_random']):>24}"
        )
    print(
        json.dumps(
            {
                "grasps": None if a.models else a.grasps,
                "models": a.models,
                "rows": table,
                "oracle": oracle,
                "success_rate": {
                    split: float(aset["success"].mean()) for split, aset in sets.items()
                },
            }
        )
    )


if __name__ == "__main__":
    main()
