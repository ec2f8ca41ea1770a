"""Does robot training beat random weights? Trains recipes with several seeds and measures them on
the held-out objects, with intervals, the way the product does (workers/evaluate.py), without a
server.

    python bench/representation.py --variants all,identity,random --seeds 0,1,2 [--cache DIR]
        [--transfer SET]

Data: the simulated robot (curiosity.robot.sim) builds records in this process's pool; they become
arrays through the job's own code (curiosity.workers.data.store.training_data / eval_data), so the
figures are those a training job would produce from the same records. Collected records are cached
(--cache) so that variants and seeds share one data set.

Choosing (recipes, checkpoints) happens on the validation objects (views of training-split objects
held out of training); the held-out (eval) objects are only reported. The table prints both, and the
last line is one JSON object of the figures. Every trained variant is also paired with one of them
on the validation objects (--validation-against, the preset by default): per seed and object, the
difference of R@1 and mAP, averaged over the seeds, with an interval that resamples objects: what
a recipe change is decided by. With --transfer (a set from `curiosity transfer build`)
every variant and baseline is also measured on the transfer set's protocols
(curiosity.workers.transfer), which are reported, never chosen on.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curiosity.robot.sim.collector import Collector, SimConfig, Task  # noqa: E402
from curiosity.service import preprocess  # noqa: E402
from curiosity.service.interactions.schema import fit_poke_line  # noqa: E402
from curiosity.service.jobs.presets import ASKING_FIELDS, TrainConfig, make_config  # noqa: E402

ALL = ["grasp", "push", "poke", "identity"]


def paper_row(tasks: list[str], **more) -> dict:
    """A row as the paper trains it: every task named trains the root."""
    return {"tasks": tasks, "head_only": [], **more}


VARIANTS = {  # name -> config overrides of the preset; "random" is the untrained network
    "preset": {},  # the preset as it is (the cpu preset: poke trains its head only)
    "all": paper_row(ALL),
    "identity": paper_row(["identity"]),
    "grasp": paper_row(["grasp"]),  # the grasp head alone: what more grasps or steps buy it
    "autoencoder": paper_row(["autoencoder"]),
    **{f"no_{t}": paper_row([x for x in ALL if x != t]) for t in ALL},
    # all tasks with the paper's poke: its line target, poke's images not augmented
    "all_line_poke": paper_row(ALL, poke_target="line", augment=["identity", "grasp"]),
    # all tasks, the paper's 18-bin grasp head with patches turned by any multiple of 10 degrees
    # (every grasp teaches every angle bin): the cpu preset's head before its turned one
    "all_turn10": paper_row(ALL, grasp_angles="bins", grasp_turn_deg=10),
    # the preset with colour jitter on its augmented images (TrainConfig.colour_jitter): half and
    # the whole of the colour-shift protocols' range
    "colour_half": {"colour_jitter": 0.5},
    "colour_full": {"colour_jitter": 1.0},
    # the whole range on one view of each identity pair only: the other as the camera saw it
    "colour_one": {"colour_jitter": 1.0, "colour_pairs": "one"},
    # the preset with a share of its augmented whole images turned grey (TrainConfig.grayscale):
    # SimCLR's 0.2, and half, where most identity pairs match a colour view to a grey one
    "grey_20": {"grayscale": 0.2},
    "grey_50": {"grayscale": 0.5},
    "blur_50": {"blur": 0.5},
}


def _row(record) -> tuple[SimpleNamespace, dict[str, bytes]]:
    """A robot record as the Interaction row the server would store (derived fields included)."""
    blobs = {hashlib.sha256(im.data).hexdigest(): im.data for im in record.images}
    row = SimpleNamespace(
        id=record.id,
        kind=record.kind,
        object_id=record.object_id,
        meta=record.meta,
        images=[
            SimpleNamespace(sha256=hashlib.sha256(im.data).hexdigest()) for im in record.images
        ],
    )
    b = record.body
    if record.kind == "grasp":
        row.u, row.v, row.success, row.angle_bin = (
            b.u,
            b.v,
            b.success,
            preprocess.angle_bin(b.theta_deg),
        )
    elif record.kind == "push":
        row.x_start, row.y_start, row.x_final, row.y_final, row.z_height = (
            b.x_start,
            b.y_start,
            b.x_final,
            b.y_final,
            b.z_height,
        )
    elif record.kind == "poke":
        row.poke_slope, row.poke_intercept = fit_poke_line(list(b.series))
    return row, blobs


def changed_fields(cfg) -> dict:
    """The config's training fields that differ from TrainConfig's defaults (how a model is asked,
    ASKING_FIELDS, does not make another model)."""
    default = TrainConfig().to_dict()
    return {k: v for k, v in cfg.to_dict().items() if v != default[k] and k not in ASKING_FIELDS}


def collect(
    counts: dict[str, int], seed: int, workers: int, cache: Path | None, light: str = "mild"
):
    """Rows and blobs for `counts` records per kind, in a world whose light is drawn as `light`
    says (SimConfig.light); each kind is cached apart, and a larger count re-uses a smaller one's
    records (record i of a kind is the same for a seed whatever else)."""
    rows, blobs = [], {}
    for kind, n in counts.items():
        have: list = []
        name = kind if light == "mild" else f"{kind}.{light}"  # the cache file's
        if cache is not None:
            done = sorted(
                (int(p.stem.rsplit("-", 1)[1]), p) for p in cache.glob(f"{name}-{seed}-*.pkl")
            )
            # the largest cache up to n, or failing that the smallest above it (its first n records)
            usable = [(m, p) for m, p in done if m <= n][-1:] or [(m, p) for m, p in done if m > n][
                :1
            ]
            if usable:
                m, path = usable[0]
                have, b = pickle.loads(path.read_bytes())
                blobs.update(b)
        if len(have) < n:
            tasks = [Task(kind, i) for i in range(len(have), n)]
            new_blobs = {}
            with Collector(SimConfig(seed=seed, light=light), workers) as c:
                for record in c.run(tasks):
                    row, b = _row(record)
                    have.append(row)
                    new_blobs.update(b)
            blobs.update(new_blobs)
            if cache is not None:
                cache.mkdir(parents=True, exist_ok=True)
                keep = {im.sha256 for r in have for im in r.images}
                (cache / f"{name}-{seed}-{n}.pkl").write_bytes(
                    pickle.dumps((have, {k: blobs[k] for k in keep}))
                )
        rows += have[:n]
    rows.sort(key=lambda r: r.id)
    return rows, blobs


def grasp_trial(model, cfg: TrainConfig, object_ids, seed: int = 0, prior: float = 0.5) -> dict:
    """The same episode twice per object (same pose, same grasp point): once at a random angle,
    once at the angle the grasp head likes best. Success rates of each, and the head's balanced
    accuracy and AUC on the random-angle episodes (labelled by the physics, on these objects)."""
    import torch

    from curiosity.robot.sim.grasp import grasp
    from curiosity.robot.sim.objects import get_object
    from curiosity.robot.sim.world import World
    from curiosity.workers.evaluate import grasp_metrics, grasp_probabilities

    def probabilities(image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        patch = preprocess.crop_patch(image, w / 2, h / 2, cfg.grasp_patch_px, cfg.input_size)
        with torch.no_grad():
            return grasp_probabilities(model, patch[None])[0]

    def best_angle(image: np.ndarray) -> float:
        return float(np.argmax(probabilities(image))) * 180.0 / preprocess.ANGLE_BINS

    world = World()
    random_ok, chosen_ok, p_executed = [], [], []
    try:
        for i, oid in enumerate(object_ids):
            spec = get_object(oid)
            g = grasp(world, spec, np.random.default_rng([seed, i]))
            random_ok.append(g.success)
            p_executed.append(probabilities(g.image)[preprocess.angle_bin(g.theta_deg)])
            chosen_ok.append(
                grasp(
                    world, spec, np.random.default_rng([seed, i]), choose_theta=best_angle
                ).success
            )
    finally:
        world.close()
    r, c = float(np.mean(random_ok)), float(np.mean(chosen_ok))
    m = grasp_metrics(np.array(p_executed), np.array(random_ok), prior)
    return {
        "objects": len(random_ok),
        "random_angle_success": r,
        "head_angle_success": c,
        "ratio": c / r if r else float("inf"),
        "balanced_accuracy": m["grasp_balanced_accuracy"],
        "auc": m["grasp_auc"],
    }


_world = None


def _init_grasp_world() -> None:
    global _world
    from curiosity.robot.sim.world import World

    _world = World()


def _grasp_episode(task: tuple[str, int, str, int]) -> tuple:
    from curiosity.robot.sim.grasp import grasp
    from curiosity.robot.sim.objects import get_object

    split, i, object_id, seed = task
    g = grasp(
        _world,
        get_object(object_id),
        np.random.default_rng([seed, 0 if split == "validation" else 1, i]),
    )
    return split, object_id, preprocess.angle_bin(g.theta_deg), bool(g.success), g.image


def grasp_sets(n: int, seed: int, workers: int, cache: Path | None) -> dict[str, dict]:
    """n fresh random-angle grasp episodes on validation objects and n on held-out objects, labelled
    by the physics (the recorded validation grasps are too few to decide anything): per split the
    grasp images (as stored, 224 px), angle bins, outcomes and object ids."""
    import multiprocessing as mp

    from curiosity.robot.sim.objects import eval_objects, train_objects
    from curiosity.workers.data.store import is_validation

    path = cache / f"graspset-{seed}-{n}.pkl" if cache is not None else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    objects = {
        "validation": [o for o in train_objects() if is_validation(o)],
        "held_out": list(eval_objects()),
    }
    tasks = [
        (split, i, ids[i % len(ids)], seed) for split, ids in objects.items() for i in range(n)
    ]
    with mp.get_context("spawn").Pool(workers, initializer=_init_grasp_world) as pool:
        episodes = pool.map(_grasp_episode, tasks, chunksize=8)
    sets = {
        split: {
            "objects": np.array([e[1] for e in episodes if e[0] == split]),
            "bins": np.array([e[2] for e in episodes if e[0] == split]),
            "success": np.array([e[3] for e in episodes if e[0] == split]),
            "images": np.stack([e[4] for e in episodes if e[0] == split]),
        }
        for split in objects
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(sets))
    return sets


def score_grasp_sets(
    model, cfg: TrainConfig, sets: dict[str, dict], prior: float = 0.5, boot: int = 500
) -> dict:
    """The grasp head's AUC and balanced accuracy on each grasp set, with 95% intervals resampling
    objects (grasps of one object are not independent). `prior`: balanced accuracy's threshold
    (curiosity.workers.evaluate.grasp_metrics). Also each set's mean p (against its success rate:
    the head's calibration) and held-out balanced accuracy at the threshold that best splits the
    validation set (chosen on validation objects only)."""
    from curiosity.workers.evaluate import grasp_metrics, grasp_probabilities

    out, probs = {}, {}
    for split, g in sets.items():
        h, w = g["images"].shape[1:3]
        patches = np.stack(
            [
                preprocess.crop_patch(im, w / 2, h / 2, cfg.grasp_patch_px, cfg.input_size)
                for im in g["images"]
            ]
        )
        p = probs[split] = grasp_probabilities(model, patches, g["bins"])
        m = grasp_metrics(p, g["success"], prior)
        groups = [np.flatnonzero(g["objects"] == o) for o in np.unique(g["objects"])]
        rng, draws = np.random.default_rng(0), []
        for _ in range(boot):
            idx = np.concatenate([groups[j] for j in rng.integers(0, len(groups), len(groups))])
            d = grasp_metrics(p[idx], g["success"][idx], prior)
            draws.append((d["grasp_auc"], d["grasp_balanced_accuracy"]))
        lo, hi = np.nanpercentile(
            np.array(draws, float), [2.5, 97.5], axis=0
        )  # a one-class draw: no AUC
        out.update(
            {
                f"{split}_grasp_auc": m["grasp_auc"],
                f"{split}_grasp_auc_low": float(lo[0]),
                f"{split}_grasp_auc_high": float(hi[0]),
                f"{split}_grasp_balanced": m["grasp_balanced_accuracy"],
                f"{split}_grasp_balanced_low": float(lo[1]),
                f"{split}_grasp_balanced_high": float(hi[1]),
                f"{split}_grasp_n": len(p),
                f"{split}_grasp_mean_p": float(p.mean()),
            }
        )
    # calibration aside: the threshold that validation grasps choose
    if "validation" in sets and "held_out" in sets:
        y = sets["validation"]["success"].astype(bool)
        grid = np.linspace(0.01, 0.99, 99)
        t = float(
            grid[
                np.argmax(
                    [
                        grasp_metrics(probs["validation"], y, float(c))["grasp_balanced_accuracy"]
                        for c in grid
                    ]
                )
            ]
        )
        out["validation_threshold"] = t
        out["held_out_grasp_balanced_at_validation_threshold"] = grasp_metrics(
            probs["held_out"], sets["held_out"]["success"], t
        )["grasp_balanced_accuracy"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--variants", default="all,identity,random")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        help="config override key=json, e.g. stage2_cycles=200",
    )
    ap.add_argument("--grasps", type=int, default=600)
    ap.add_argument("--pushes", type=int, default=300)
    ap.add_argument("--pokes", type=int, default=300)
    ap.add_argument("--views", type=int, default=200)
    ap.add_argument("--eval-objects", type=int, default=250)
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument(
        "--light",
        default="mild",
        choices=["mild", "kelvin"],
        help="how the world draws each look's light colour (SimConfig.light)",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument(
        "--save",
        type=Path,
        default=None,
        help="keep each trained checkpoint here (reused when present)",
    )
    ap.add_argument(
        "--grasp-trials", type=int, default=0, help="held-out objects for the grasp-choice trial"
    )
    ap.add_argument(
        "--grasp-set",
        type=int,
        default=0,
        help=(
            "score the grasp head on this many fresh labelled grasps on validation and on "
            "held-out objects"
        ),
    )
    ap.add_argument(
        "--transfer",
        type=Path,
        default=None,
        help=(
            "a transfer set (curiosity transfer build): every variant and baseline also "
            "measured on it"
        ),
    )
    ap.add_argument(
        "--validation-against",
        default="preset",
        help=(
            "a trained variant that every other is paired with on the validation objects: per "
            "seed and object, the difference of R@1 and mAP, averaged over seeds"
        ),
    )
    a = ap.parse_args()

    from curiosity.workers.data.store import eval_data, training_data
    from curiosity.workers.evaluate import (
        average_methods,
        compare,
        embed,
        evaluate_baselines,
        evaluate_features,
        grasp_prior,
        head_metrics,
        validation_means,
        validation_per_object,
    )
    from curiosity.workers.train import load_model, train

    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)}
    cfg0 = make_config(a.preset, **overrides)
    t0 = time.perf_counter()
    counts = {
        "grasp": a.grasps,
        "push": a.pushes,
        "poke": a.pokes,
        "views": a.views,
        "eval": a.eval_objects,
    }
    rows, blobs = collect(counts, a.data_seed, a.workers, a.cache, a.light)
    store = blobs  # a dict has the blob store's get(sha)
    held = [r for r in rows if r.meta.get("split") == "eval"]
    train_rows = [r for r in rows if r.meta.get("split") != "eval"]
    data, validation = training_data(train_rows, store, cfg0)
    ev = eval_data(held, store, cfg0)
    print(
        f"data: {data.counts()} validation: {validation.counts()} held-out images {len(ev.images)} "
        f"({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )
    tset = timages = None
    if a.transfer is not None:
        from curiosity.workers import transfer

        tset = transfer.load_transfer_set(a.transfer)
        timages = transfer.protocol_images(tset, cfg0.input_size)
        print(f"transfer set: {tset.n_objects} objects, {len(tset.object_ids)} views", flush=True)
    transfer_runs: dict[str, list] = {}

    results: dict[str, dict] = {}
    runs: dict[str, list] = {}
    for variant in a.variants.split(","):
        if variant == "random":
            continue
        for seed in (int(s) for s in a.seeds.split(",")):
            cfg = make_config(a.preset, **{**overrides, **VARIANTS[variant], "seed": seed})
            t = time.perf_counter()
            # other config or data: another model; fields at their defaults are left out, so that a
            # field added later does not orphan the models saved before it
            world = [a.data_seed] if a.light == "mild" else [a.data_seed, a.light]
            key = json.dumps([changed_fields(cfg), counts, *world], sort_keys=True)
            name = f"{variant}-seed{seed}-" + hashlib.sha256(key.encode()).hexdigest()[:10]
            saved = a.save / f"{name}.pt" if a.save else None
            if saved is not None and saved.exists():
                model, _, stats = load_model(saved.read_bytes())
                # the same training; asked as this run's config says (ASKING_FIELDS)
                model.cfg = cfg
                res = SimpleNamespace(model=model, stats=stats)
            else:
                res = train(data, cfg)
                if saved is not None:
                    saved.parent.mkdir(parents=True, exist_ok=True)
                    saved.write_bytes(res.checkpoint)
            train_s = time.perf_counter() - t
            r = evaluate_features(embed(res.model, ev.images), ev)
            r["validation_per_object"] = validation_per_object(res.model, validation)
            r["validation"] = validation_means(r["validation_per_object"])
            r["heads"] = head_metrics(res.model, validation, res.stats)
            prior = grasp_prior(res.stats)
            if a.grasp_trials and "grasp" in cfg.tasks:
                from curiosity.robot.sim.objects import eval_objects, train_objects
                from curiosity.workers.data.store import is_validation

                val_objects = [o for o in train_objects() if is_validation(o)][: a.grasp_trials]
                r["heads"].update(
                    {
                        f"val_trial_{k}": v
                        for k, v in grasp_trial(res.model, cfg, val_objects, seed, prior).items()
                    }
                )
                r["heads"].update(
                    {
                        f"heldout_trial_{k}": v
                        for k, v in grasp_trial(
                            res.model, cfg, eval_objects()[: a.grasp_trials], seed, prior
                        ).items()
                    }
                )
            if a.grasp_set and "grasp" in cfg.tasks:
                sets = grasp_sets(a.grasp_set, a.data_seed + 99, a.workers, a.cache)
                r["heads"].update(score_grasp_sets(res.model, cfg, sets, prior))
            r["train_s"] = train_s
            if tset is not None:
                transfer_runs.setdefault(variant, []).append(
                    transfer.score_method(transfer.features_of(res.model, timages), tset)
                )
            runs.setdefault(variant, []).append(r)
            heads = {k: round(v, 3) for k, v in r["heads"].items() if isinstance(v, float)}
            print(
                f"{variant} seed {seed}: held-out inst R@1 {r['instance']['recall@1']:.3f} mAP "
                f"{r['instance']['mAP']:.3f} | validation {r['validation']} | heads {heads} | "
                f"{r['train_s']:.0f} s",
                flush=True,
            )
        results[variant] = average_methods(runs[variant])
        results[variant]["validation"] = {
            k: float(np.mean([r["validation"][k] for r in runs[variant]]))
            for k in runs[variant][0]["validation"]
        }
        results[variant]["heads"] = {
            k: float(np.mean([r["heads"][k] for r in runs[variant]]))
            for k in runs[variant][0]["heads"]
            if isinstance(runs[variant][0]["heads"][k], float)
        }
    base = evaluate_baselines(cfg0, ev)
    results.update(base)
    print(
        f"\n{'method':14} {'inst R@1':>22} {'inst mAP':>22} {'cat mAP':>22} {'probe':>6}  vs "
        "random: inst R@1 / mAP"
    )
    for name, r in results.items():
        cells = [
            f"{r[lv][m]:.3f} [{r['intervals'][lv][m][0]:.3f},{r['intervals'][lv][m][1]:.3f}]"
            for lv, m in (("instance", "recall@1"), ("instance", "mAP"), ("category", "mAP"))
        ]
        probe = (
            "-" if r.get("linear_probe_accuracy") is None else f"{r['linear_probe_accuracy']:.3f}"
        )
        vs = ""
        if name != "random_init":
            c = compare(r, results["random_init"])
            vs = "  ".join(
                f"{c['instance'][m]['diff']:+.3f} "
                f"[{c['instance'][m]['low']:+.3f},{c['instance'][m]['high']:+.3f}] "
                f"{c['instance'][m]['verdict']}"
                for m in ("recall@1", "mAP")
            )
        print(f"{name:14} {cells[0]:>22} {cells[1]:>22} {cells[2]:>22} {probe:>6}  {vs}")
        for extra in ("validation", "heads"):
            if extra in r:
                print(f"{'':14} {extra}: " + " ".join(f"{k} {v:.3f}" for k, v in r[extra].items()))
    summary = {
        name: {
            "instance_R@1": r["instance"]["recall@1"],
            "instance_mAP": r["instance"]["mAP"],
            "category_mAP": r["category"]["mAP"],
            "intervals": r["intervals"],
            **({"validation": r["validation"]} if "validation" in r else {}),
            **({"heads": r["heads"]} if "heads" in r else {}),
        }
        for name, r in results.items()
    }
    summary["config"] = {
        k: getattr(cfg0, k)
        for k in ("preset", "stage1_iters", "stage2_cycles", "batch_size", "lr", "width")
    }
    summary["comparisons"] = {
        n: compare(r, results["random_init"]) for n, r in results.items() if n != "random_init"
    }
    refs = (
        "all",
        "identity",
        "autoencoder",
    )  # the paper's ordering, top first: each trained variant
    pairs = [
        (a, b)
        for a in runs
        for b in refs  # against every reference below it (any other: all three)
        if b in results and a != b and (a not in refs or refs.index(a) < refs.index(b))
    ]
    for one, other in pairs:
        c = compare(results[one], results[other])
        summary["comparisons"][f"{one}_vs_{other}"] = c
        print(
            f"{one} vs {other}: "
            + "  ".join(
                f"{lv} {m} {c[lv][m]['diff']:+.3f} [{c[lv][m]['low']:+.3f}, "
                f"{c[lv][m]['high']:+.3f}] {c[lv][m]['verdict']}"
                for lv, m in (("instance", "recall@1"), ("instance", "mAP"), ("category", "mAP"))
            )
        )
    if a.validation_against in runs:
        summary["validation_comparisons"] = {}
        print(f"\nvalidation, paired by seed and object against {a.validation_against}:")
        for v in runs:
            if v != a.validation_against:
                c = validation_paired(runs[v], runs[a.validation_against])
                summary["validation_comparisons"][f"{v}_vs_{a.validation_against}"] = c
                print(
                    f"{v}: "
                    + "  ".join(
                        f"{k} {x['diff']:+.3f} [{x['low']:+.3f}, {x['high']:+.3f}] {x['verdict']}"
                        for k, x in c.items()
                    )
                )
    if tset is not None:
        methods = {
            **{v: transfer.average(rs) for v, rs in transfer_runs.items()},
            **transfer.baselines(cfg0, tset, timages),
        }
        print(
            f"\ntransfer set ({tset.n_objects} objects x "
            f"{len(tset.object_ids) // tset.n_objects} views; far viewpoints >= "
            f"{transfer.FAR_DEG:.0f} degrees apart):"
        )
        print("\n".join(transfer.table(methods)))
        figures = {
            name: {
                p: {m: r[p][m] for m in r[p]["per_object"]} | {"intervals": r[p]["intervals"]}
                for p in (*transfer.PROTOCOLS, "probe")
                if p in r
            }
            for name, r in methods.items()
        }
        summary["transfer"] = {
            **{k: v for k, v in transfer.about(tset, a.transfer).items() if k != "source"},
            "methods": figures,
            "vs_random_init": {
                v: transfer.compare(methods[v], methods["random_init"]) for v in transfer_runs
            },
        }
    print(json.dumps(summary, default=float))


def validation_paired(runs: list[dict], reference: list[dict]) -> dict:
    """Each validation figure of one variant minus the reference's, paired by object over the
    seeds both ran (each seed's per-object figures averaged; the same validation objects in
    every run), with an interval that resamples objects."""
    from curiosity.workers.evaluate import paired_difference

    n = min(len(runs), len(reference))

    def seeds_mean(rs: list[dict], k: str) -> np.ndarray:
        return np.nanmean([r["validation_per_object"][k] for r in rs[:n]], axis=0)

    return {
        k: paired_difference(seeds_mean(runs, k), seeds_mean(reference, k))
        for k in reference[0]["validation_per_object"]
    }


if __name__ == "__main__":
    main()
