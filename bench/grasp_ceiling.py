"""How predictable is a grasp's outcome in the simulated world at all? An upper
bound for the grasp head.

    python bench/grasp_ceiling.py [--grasps 2000] [--angle-objects 96] [--workers 2]

Runs random-angle grasp episodes on training objects (the robot's own distribution, no images) and
records what a perfect perception would know: the footprint's width along the jaws' closing
direction (whole object, and only the part under the fingers), across it, where the grasp point
lies from the footprint's centre, the object's mass, category and material. A gradient-boosted
classifier on those features, trained on some objects' grasps and tested on other objects'
grasps, is the best a grasp head could hope for with that many grasps: the head has to see all of
this in a 107-pixel patch. Rows: growing training sets (the demo has 534 training grasps), and
feature subsets (angle alone, category alone).

What choosing the angle can buy (`--angle-objects`, held-out objects): each object's episode run at
12 angles 15 degrees apart with the same pose and grasp point; a random angle succeeds as often as
the mean over the 12, the footprint's narrowest direction as a geometric oracle does, and "the
best of the 12" is the ceiling of any angle chooser at that point (a little flattered: one outcome
per angle). The best-angle target (1.5x a random angle) is read against these.
The last line is one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

_world = None


def _init() -> None:
    global _world
    from curiosity.robot.sim.world import World

    _world = World(64, 64)  # no image is rendered; the camera size does not matter


def episode(i: int, seed: int) -> dict:
    """One random-angle grasp as the collector runs it, with the geometry the outcome came from."""
    import curiosity.robot.sim.grasp as sim_grasp
    from curiosity.robot.sim.objects import get_object, train_objects
    from curiosity.robot.sim.world import narrowest_direction

    seen = {}

    def narrowest(points):  # the footprint the episode computes before it grasps
        seen["points"] = points.copy()
        return narrowest_direction(points)

    sim_grasp.narrowest_direction = narrowest  # this process only runs episodes
    rng = np.random.default_rng([seed, 1, i])
    objects = train_objects()
    spec = get_object(objects[int(rng.integers(len(objects)))])
    g = sim_grasp.grasp(_world, spec, rng, render=False)
    pts = seen["points"]
    t = math.radians(g.theta_deg)
    jaw, across = np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])
    rel = pts - np.array([g.x, g.y])
    along, side = rel @ jaw, rel @ across
    under = (
        np.abs(side) < 0.011
    )  # points under the fingers' width (curiosity.robot.sim.gripper.FINGER_HALF)
    centre = (pts.min(0) + pts.max(0)) / 2 - np.array([g.x, g.y])
    return {
        "object": spec.object_id,
        "category": spec.category,
        "material": spec.material.name,
        "success": bool(g.success),
        "angle_from_narrowest": (g.theta_deg - g.narrowest_deg) % 180.0,
        "width_along": float(np.ptp(along)),
        "width_across": float(np.ptp(side)),
        "width_under_fingers": float(np.ptp(along[under])) if under.sum() > 1 else 0.0,
        "centre_along": float(centre @ jaw),
        "centre_across": float(centre @ across),
        "mass": spec.mass,
    }


def _episode(args):
    return episode(*args)


ANGLES = 12


def angles_episode(args: tuple[int, str, int]) -> tuple[str, list[bool], bool]:
    """One held-out object's episode at ANGLES angles and at its narrowest direction,
    same pose and point."""
    from curiosity.robot.sim.grasp import grasp
    from curiosity.robot.sim.objects import get_object

    i, object_id, seed = args
    spec = get_object(object_id)
    at = [
        grasp(
            _world,
            spec,
            np.random.default_rng([seed, 2, i]),
            theta_deg=180.0 * k / ANGLES,
            render=False,
        ).success
        for k in range(ANGLES)
    ]
    narrow = grasp(
        _world,
        spec,
        np.random.default_rng([seed, 2, i]),
        theta_std_around_narrowest=0.0,
        render=False,
    )
    return object_id, at, bool(narrow.success)


def features(rows: list[dict], which: str) -> np.ndarray:
    cats = sorted({r["category"] for r in rows})
    mats = sorted({r["material"] for r in rows})
    angle = np.radians([r["angle_from_narrowest"] for r in rows])
    parts = {
        "angle": np.column_stack([np.cos(2 * angle), np.sin(2 * angle)]),
        "category": np.array([[r["category"] == c for c in cats] for r in rows], float),
        "material": np.array([[r["material"] == m for m in mats] for r in rows], float),
        "geometry": np.array(
            [
                [
                    r[k]
                    for k in (
                        "width_along",
                        "width_across",
                        "width_under_fingers",
                        "centre_along",
                        "centre_across",
                        "mass",
                    )
                ]
                for r in rows
            ]
        ),
    }
    cols = [parts[p] for p in which.split("+")]
    return np.column_stack(cols)


def main() -> None:
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.metrics import balanced_accuracy_score, roc_auc_score

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--grasps", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=5, help="random object splits per row")
    ap.add_argument(
        "--angle-objects",
        type=int,
        default=96,
        help="held-out objects for the angle-choice ceiling",
    )
    a = ap.parse_args()

    from curiosity.robot.sim.objects import eval_objects

    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.workers, initializer=_init) as pool:
        rows = pool.map(_episode, [(i, a.seed) for i in range(a.grasps)], chunksize=8)
        rows_s = time.perf_counter() - t0
        held = list(eval_objects())[: a.angle_objects]
        angled = pool.map(angles_episode, [(i, o, a.seed) for i, o in enumerate(held)], chunksize=2)
    y = np.array([r["success"] for r in rows])
    objects = sorted({r["object"] for r in rows})
    obj_of = np.array([objects.index(r["object"]) for r in rows])
    print(
        f"{len(rows)} grasps on {len(objects)} objects in {rows_s:.0f} s; {y.mean():.0%} succeed",
        flush=True,
    )

    def score(which: str, n_train: int) -> dict:
        X = features(rows, which)
        aucs, bals = [], []
        for rep in range(a.repeats):  # a quarter of the objects are the test set, never trained on
            test_obj = np.random.default_rng([a.seed, rep]).permutation(len(objects))[
                : len(objects) // 4
            ]
            test = np.isin(obj_of, test_obj)
            train = np.flatnonzero(~test)[:n_train]
            model = HistGradientBoostingClassifier(
                max_iter=200, learning_rate=0.05, random_state=rep
            )
            p = model.fit(X[train], y[train]).predict_proba(X[test])[:, 1]
            aucs.append(roc_auc_score(y[test], p))
            bals.append(
                balanced_accuracy_score(y[test], p > y[train].mean())
            )  # as the head is scored
        return {
            "features": which,
            "train_grasps": int(min(n_train, (~test).sum())),
            "auc": float(np.mean(aucs)),
            "auc_sd": float(np.std(aucs)),
            "balanced_accuracy": float(np.mean(bals)),
            "balanced_accuracy_sd": float(np.std(bals)),
        }

    full = "angle+geometry+category+material"
    n_max = int(a.grasps * 0.75)
    table = [
        score(which, n_max)
        for which in ("angle", "category", "angle+category", "angle+geometry", full)
    ]
    table += [score(full, n) for n in (250, 534, 1000) if n < n_max]
    print(
        f"\n{'features known perfectly':36} {'train grasps':>12} {'AUC':>13} {'balanced acc':>13}"
    )
    for r in table:
        print(
            f"{r['features']:36} {r['train_grasps']:>12} {r['auc']:>7.3f} ±{r['auc_sd']:.3f} "
            f"{r['balanced_accuracy']:>7.3f} ±{r['balanced_accuracy_sd']:.3f}"
        )
    print(
        "(test: grasps on a quarter of the objects, never trained on; ± is the sd over "
        "object splits)"
    )

    at = np.array([r[1] for r in angled], float)
    choice = {
        "objects": len(angled),
        "random_angle": float(at.mean()),
        "narrowest": float(np.mean([r[2] for r in angled])),
        f"best_of_{ANGLES}": float(at.max(1).mean()),
    }
    print(
        f"\nthe same episode at {ANGLES} angles on {len(angled)} held-out objects: success rate (x "
        "a random angle)"
    )
    for k in ("random_angle", "narrowest", f"best_of_{ANGLES}"):
        print(f"  {k:16} {choice[k]:.3f} ({choice[k] / choice['random_angle']:.2f}x)")
    print(
        json.dumps(
            {
                "grasps": len(rows),
                "objects": len(objects),
                "success_rate": float(y.mean()),
                "rows": table,
                "angle_choice": choice,
            }
        )
    )


if __name__ == "__main__":
    main()
