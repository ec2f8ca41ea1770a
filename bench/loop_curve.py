"""Benchmark: the curiosity loop's learning curves, policy against policy, from finished loops.

Reads the `loop.json` of each loop's data directory (`curiosity loop ... --candidates`: every
round's own model measured on the held-out objects, promoted or not) and prints, per round, the
grasps collected so far and each policy's success with its 95% interval over objects: the served
model's (what the robot gets, after the promotion rule) and the round's own model's (the learning
curve of training on more grasps). Every loop measures the same held-out episodes, so each policy
is compared with the random sampler (the baseline of the same run) and with the `random` loop's
same round, paired object by object. Last, for each map policy, the fewest grasps at which its own
model reaches the random loop's final-round success (the target: at most 60% of random's grasps).

    python bench/loop_curve.py random=DIR curious=DIR [greedy=DIR]

A table for people, then one JSON object of the figures as the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import emit, fmt_table  # noqa: E402
from curiosity.robot.sim.trials import bootstrap_ci, compare  # noqa: E402


def load(path: Path) -> dict:
    """The finished loop of a data directory: its rounds and the random
    sampler's per-object figures."""
    result = json.loads((path / "loop.json").read_text()).get("result")
    if result is None:
        raise SystemExit(f"{path}: its loop has not finished (run `curiosity loop` there again)")
    state = {"rounds": result["rounds"], "random": result["random_per_object"]}
    missing = [r["round"] for r in state["rounds"] if "candidate_per_object" not in r]
    if missing:
        raise SystemExit(
            f"{path}: rounds {missing} have no per-object figures: run the loop again with "
            "--candidates"
        )
    return state


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("loops", nargs="+", help="policy=DIR, one of them random=DIR")
    a = ap.parse_args()
    loops = {p: load(Path(d)) for p, d in (s.split("=", 1) for s in a.loops)}
    if "random" not in loops:
        raise SystemExit("give the random loop too (random=DIR): the curves are compared with it")
    sampler = np.array(loops["random"]["random"])
    rows, figures = (
        [],
        {
            "sampler_success": float(sampler.mean()),
            "sampler_ci": list(bootstrap_ci(sampler)),
            "loops": {},
        },
    )
    for policy, state in loops.items():
        curve = []
        for r, row in enumerate(state["rounds"]):
            own = np.array(row["candidate_per_object"])
            served = np.array(
                row.get("heldout_per_object")
                or next(
                    x["candidate_per_object"]
                    for x in state["rounds"]
                    if x["model_id"] == row["served"]
                )
            )
            base = (
                np.array(loops["random"]["rounds"][r]["candidate_per_object"])
                if r < len(loops["random"]["rounds"])
                else None
            )
            vs_loop = compare(own, base) if base is not None and policy != "random" else None
            point = {
                "round": r,
                "grasps": row["grasps_total"],
                "promoted": row["promoted"],
                "own": float(own.mean()),
                "own_ci": list(bootstrap_ci(own)),
                "served": float(served.mean()),
                "own_vs_sampler": compare(own, sampler),
                "own_vs_random_loop": vs_loop,
            }
            curve.append(point)
            c = point["own_vs_sampler"]
            rows.append(
                [
                    policy,
                    r,
                    row["grasps_total"],
                    "yes" if row["promoted"] else "no",
                    f"{served.mean():.3f}",
                    f"{own.mean():.3f} [{point['own_ci'][0]:.3f}, {point['own_ci'][1]:.3f}]",
                    f"{c['ratio']:.2f} [{c['ratio_ci'][0]:.2f}, {c['ratio_ci'][1]:.2f}]",
                    ""
                    if vs_loop is None
                    else f"{vs_loop['diff']:+.3f} [{vs_loop['diff_ci'][0]:+.3f}, "
                    f"{vs_loop['diff_ci'][1]:+.3f}] {vs_loop['verdict']}",
                ]
            )
        figures["loops"][policy] = curve
    final = figures["loops"]["random"][-1]
    for policy, curve in figures["loops"].items():
        if policy == "random":
            continue
        reached = next((p for p in curve if p["own"] >= final["own"]), None)
        figures["loops"][policy] = {
            "curve": curve,
            "grasps_to_random_final": reached and reached["grasps"],
            "share_of_random_grasps": reached and reached["grasps"] / final["grasps"],
            # round 0 is random grasps in every loop: reaching it there says nothing of the policy
            "reached_in_round_0": bool(reached and reached["round"] == 0),
        }
    figures["loops"]["random"] = {"curve": figures["loops"]["random"]}
    print(
        fmt_table(
            [
                "policy",
                "round",
                "grasps so far",
                "promoted",
                "served",
                "own model [95%]",
                "own x sampler [95%]",
                "own - random loop's, paired [95%]",
            ],
            rows,
        )
    )
    print(
        "random sampler on the same episodes: "
        f"{sampler.mean():.3f} [{figures['sampler_ci'][0]:.3f}, {figures['sampler_ci'][1]:.3f}]"
    )
    for policy, f in figures["loops"].items():
        if policy != "random":
            share = f["share_of_random_grasps"]
            print(
                f"{policy}: its own model reaches the random loop's final {final['own']:.3f} at "
                + (
                    "no round"
                    if share is None
                    else f"{f['grasps_to_random_final']} grasps ({share:.0%} of random's "
                    f"{final['grasps']})"
                )
                + (
                    ": in round 0, random grasps in every loop, so this says nothing of the policy"
                    if f["reached_in_round_0"]
                    else ""
                )
            )
    emit({"bench": "loop_curve", **figures})


if __name__ == "__main__":
    main()
