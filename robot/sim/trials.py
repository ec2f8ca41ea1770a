"""The served grasp map, acted on: one grasp episode per held-out object (the sim's eval split,
never trained on) with the map's best grasp and with the random sampler, on the same episodes, and
the comparison with intervals that resample objects. A loop job measures each round with it (the
map asked in the worker, curiosity.workers.loop), `curiosity demo` ends with it (the map asked
over the wire)."""

from __future__ import annotations

import numpy as np

BOOTSTRAP = 2000
HELDOUT_SEED = 7_000_000  # the held-out episodes' seed: the same for every policy, round and run


def bootstrap_ci(per_object: np.ndarray, seed: int = 0, n: int = BOOTSTRAP) -> tuple[float, float]:
    """95% percentile interval of the mean, resampling objects."""
    if len(per_object) == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = per_object[rng.integers(0, len(per_object), (n, len(per_object)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def heldout_success(
    policy: str, n_grasps: int, workers: int, url: str | None = None, key: str = "", asking=None
) -> np.ndarray:
    """Success of `n_grasps` grasp episodes on the held-out objects (round robin over the 250, so
    an object gets a second episode only past 250), as each object's mean, in object order:
    `random` the sampler, `greedy` the served model without exploration. The episodes are the
    same for every policy (one seed): the object, its pose and the aimed point differ only in the
    grasp chosen, so two policies' arrays compare object by object. The map is asked where
    `asking` says (curiosity.robot.sim.collector.Asking), by default the server at `url`."""
    from curiosity.robot.records import Grasp
    from curiosity.robot.sim.collector import Asking, Collector, SimConfig, Task

    cfg = SimConfig(
        seed=HELDOUT_SEED,
        robot_id="heldout",
        policy=policy,
        explore=0.0 if policy != "random" else None,
    )
    if policy == "random":
        asking = None
    elif asking is None:
        asking = Asking(url, key)
    outcomes: dict[str, list[float]] = {}
    with Collector(cfg, workers, asking) as collector:
        for r in collector.run([Task("heldout", i) for i in range(n_grasps)]):
            assert r.object_id is not None and isinstance(r.body, Grasp)  # a held-out grasp
            outcomes.setdefault(r.object_id, []).append(float(r.body.success))
    return np.array([np.mean(outcomes[k]) for k in sorted(outcomes)])


def compare(ours: np.ndarray, random: np.ndarray, seed: int = 0, n: int = BOOTSTRAP) -> dict:
    """The map's policy against the random sampler on the same objects: both rates with their
    intervals, the paired difference and the ratio of rates, each with a 95% interval resampling
    objects (the same resamples for both), and the verdict in words."""
    if ours.shape != random.shape or len(ours) == 0:
        raise ValueError(
            f"compare: {len(ours)} and {len(random)} episodes are not the same objects"
        )
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(ours), (n, len(ours)))
    a, b = ours[picks].mean(1), random[picks].mean(1)
    diff = np.percentile(a - b, [2.5, 97.5])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(b > 0, a / b, np.inf)
    ratio = float(ours.mean() / random.mean()) if random.mean() > 0 else float("inf")
    verdict = "beats" if diff[0] > 0 else "loses" if diff[1] < 0 else "inside the noise"
    return {
        "n_objects": int(len(ours)),
        "success": float(ours.mean()),
        "success_ci": list(bootstrap_ci(ours, seed, n)),
        "random_success": float(random.mean()),
        "random_ci": list(bootstrap_ci(random, seed, n)),
        "diff": float(ours.mean() - random.mean()),
        "diff_ci": [float(diff[0]), float(diff[1])],
        "ratio": ratio,
        "ratio_ci": [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))],
        "verdict": verdict,
    }


def verdict_line(c: dict, who: str = "the map's best grasp") -> str:
    """One line, as the demo's other verdicts: a loss or a draw said as plainly as a win."""
    word = {
        "beats": "BEATS",
        "loses": "LOSES TO",
        "inside the noise": "is NOT distinguishable from",
    }[c["verdict"]]
    lo, hi = c["success_ci"]
    rlo, rhi = c["random_ci"]
    dlo, dhi = c["diff_ci"]
    return (
        f"{who} {word} a random grasp on {c['n_objects']} held-out objects: success "
        f"{c['success']:.3f} [{lo:.3f}, {hi:.3f}] vs {c['random_success']:.3f} [{rlo:.3f}, "
        f"{rhi:.3f}], difference {c['diff']:+.3f} [{dlo:+.3f}, {dhi:+.3f}], {c['ratio']:.2f}x "
        "(paired over objects, 95%)"
    )


def _ratio(x) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.2f}"


def ratio_text(c: dict) -> str:
    """`1.53 [1.25, 1.89] beats`: a `compare` ratio with its interval and verdict (an undefined end,
    where random's resampled rate was 0, is a dash; JSON carries it as null)."""
    lo, hi = c["ratio_ci"]
    return f"{_ratio(c['ratio'])} [{_ratio(lo)}, {_ratio(hi)}] {c['verdict']}"
