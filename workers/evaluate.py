"""Evaluation as in paper Section 4, on held-out objects (curiosity.workers.data.arrays.EvalData),
built to decide.

- Retrieval with fc7 and cosine: every image is a query against every other image. Instance
  level: the other views of the query's object are the positives. Category level: the query's own
  object is taken out of the gallery and images of other objects of its category are the positives
  (so it measures categories of unseen instances, not the instance again). Per query: hit@k for
  k in KS and average precision; per object: the mean over its queries; a figure: the mean over
  objects.
- Intervals: 95% percentile bootstrap that resamples whole objects (views of one object are not
  independent). Comparisons are paired: the per-object difference between two methods on the same
  images, bootstrapped the same way. A method "beats" a baseline only when the paired interval
  lies above 0, "loses" when it lies below, and is "inside the noise" otherwise.
- Linear probe on categories: logistic regression on frozen features (standardised, projected on
  their first PROBE_DIMS principal components, which keeps it seconds, not minutes, on 2,500 images
  of 2,048 features), cross-validated with whole objects held out; its per-object accuracy is
  bootstrapped like the rest.
- Heads: held-out grasp accuracy, balanced accuracy and AUC at the executed bin, push/poke MSE in
  standardised units and RMSE in the targets' own units.
- Baselines, evaluated the same way: the random-init root (RANDOM_SEEDS networks; their per-object
  scores are averaged, so one lucky init does not decide), a colour histogram and an 8x8 thumbnail.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from sklearn.decomposition import PCA
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import StratifiedGroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from curiosity.service.jobs.presets import TrainConfig, distills
from curiosity.workers.data.arrays import (
    EvalData,
    TrainingData,
    poke_target,
    shift_colour,
    standardise,
    to_tensor,
)
from curiosity.workers.network import CuriousNet, build_model

KS = (1, 5, 10, 20)
LEVELS = ("instance", "category")
HEADLINE = (
    ("instance", "recall@1"),
    ("instance", "mAP"),
    ("category", "mAP"),
)  # what a verdict is about
RANDOM_SEEDS = (1000, 1001, 1002)  # random-init baselines: never a training seed
PROBE_DIMS = 128
BOOTSTRAP = 2000
CONFIDENCE = 0.95


@torch.no_grad()
def embed(model: CuriousNet, images: np.ndarray, batch: int = 64, layer: str = "fc7") -> np.ndarray:
    model.eval()
    return np.concatenate(
        [
            model(to_tensor(images[i : i + batch]))[layer].numpy()
            for i in range(0, len(images), batch)
        ]
    )


# ---------------------------------------------------------------- per-query scores


def query_scores(
    features: np.ndarray, object_ids: np.ndarray, categories: np.ndarray, ks=KS
) -> dict:
    """{level: {"recall@k": (N,) 0/1, "mAP": (N,) AP}} with every image a query against the others.
    A query with no positive (an object seen once; a category of one object) scores NaN."""
    f = features.astype(np.float64)
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    sim = f @ f.T
    same_obj = object_ids[:, None] == object_ids[None, :]
    same_cat = categories[:, None] == categories[None, :]
    out = {}
    for level, positive, excluded in (
        ("instance", same_obj, np.eye(len(f), dtype=bool)),
        ("category", same_cat & ~same_obj, same_obj),
    ):
        s = np.where(excluded, -np.inf, sim)
        order = np.argsort(-s, axis=1, kind="stable")
        match = np.take_along_axis(positive & ~excluded, order, axis=1)
        n_pos = match.sum(1)
        hits = np.cumsum(match, axis=1)
        ap = (match * hits / np.arange(1, match.shape[1] + 1)).sum(1) / np.maximum(n_pos, 1)
        none = n_pos == 0
        scores = {
            f"recall@{k}": np.where(none, np.nan, match[:, :k].any(1).astype(float)) for k in ks
        }
        scores["mAP"] = np.where(none, np.nan, ap)
        out[level] = scores
    return out


def per_object(values: np.ndarray, object_ids: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """Mean of each object's queries (NaN where it has none that count)."""
    out = np.full(len(objects), np.nan)
    for i, o in enumerate(objects):
        v = values[object_ids == o]
        v = v[~np.isnan(v)]
        if len(v):
            out[i] = v.mean()
    return out


# ---------------------------------------------------------------- intervals


def bootstrap_mean(
    values: np.ndarray, seed: int = 0, n: int = BOOTSTRAP
) -> tuple[float, float, float]:
    """(mean, low, high): the mean of per-object values and its percentile
    interval, resampling objects."""
    v = values[~np.isnan(values)]
    if not len(v):
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), size=(n, len(v)))].mean(1)
    a = (1 - CONFIDENCE) / 2
    return float(v.mean()), float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def verdict(low: float, high: float) -> str:
    """beats / loses / inside the noise by the interval of a difference; "not computed" when it has
    none (too few objects to resample: NaN bounds), never a draw it did not show."""
    if not (np.isfinite(low) and np.isfinite(high)):
        return "not computed"
    if low > 0:
        return "beats"
    if high < 0:
        return "loses"
    return "inside the noise"


def paired_difference(a, b) -> dict:
    """Per-object values a - b (objects in the same order; NaN where either has none): the mean
    difference, its interval resampling objects, and its verdict."""
    mean, lo, hi = bootstrap_mean(np.asarray(a, float) - np.asarray(b, float))
    return {"diff": mean, "low": lo, "high": hi, "verdict": verdict(lo, hi)}


def compare(a: dict, b: dict) -> dict:
    """Paired differences a - b over the objects both scored: {level: {metric: {diff,
    low, high, verdict}}}."""
    return {
        level: {
            metric: paired_difference(va, b["per_object"][level][metric])
            for metric, va in a["per_object"][level].items()
        }
        for level in LEVELS
    }


def summarise(per_query: dict, object_ids: np.ndarray, probe_correct: np.ndarray | None) -> dict:
    """Figures with intervals from per-query scores; the per-object scores are
    kept for comparisons."""
    objects = np.unique(object_ids)
    res: dict = {
        "n_objects": int(len(objects)),
        "n_queries": int(len(object_ids)),
        "per_object": {},
        "intervals": {},
    }
    for level in LEVELS:
        res[level], res["intervals"][level], res["per_object"][level] = {}, {}, {}
        for metric, values in per_query[level].items():
            po = per_object(values, object_ids, objects)
            mean, lo, hi = bootstrap_mean(po)
            res[level][metric] = mean
            res["intervals"][level][metric] = [lo, hi]
            res["per_object"][level][metric] = po.tolist()
    if probe_correct is None:
        res["linear_probe_accuracy"] = None
    else:
        mean, lo, hi = bootstrap_mean(per_object(probe_correct, object_ids, objects))
        res["linear_probe_accuracy"] = mean
        res["intervals"]["linear_probe_accuracy"] = [lo, hi]
    return res


# ---------------------------------------------------------------- linear probe


def probe_predictions(
    features: np.ndarray, categories: np.ndarray, groups: np.ndarray, seed: int = 0
) -> np.ndarray:
    """Out-of-fold category predictions, folds holding out whole objects."""
    per_cat = [len(np.unique(groups[categories == c])) for c in np.unique(categories)]
    n_splits = min(5, min(per_cat))
    if n_splits < 2:
        raise ValueError("eval data: linear probe needs >= 2 objects per category")
    pred = np.empty_like(categories)
    for tr, te in StratifiedGroupKFold(n_splits, shuffle=True, random_state=seed).split(
        features, categories, groups
    ):
        dims = min(PROBE_DIMS, len(tr) - 1, features.shape[1])
        clf = make_pipeline(
            StandardScaler(),
            PCA(dims, whiten=True, random_state=seed),
            LogisticRegression(max_iter=500, C=0.1),
        )
        clf.fit(features[tr], categories[tr])
        pred[te] = clf.predict(features[te])
    return pred


def linear_probe(
    features: np.ndarray, categories: np.ndarray, groups: np.ndarray, seed: int = 0
) -> float:
    return float((probe_predictions(features, categories, groups, seed) == categories).mean())


def _probe_correct(features: np.ndarray, ev: EvalData) -> np.ndarray | None:
    """Per image 1/0 (NaN outside the categories with two or more held-out objects); None when
    fewer than two such categories exist (a small evaluation set)."""
    cats, objs = ev.categories, ev.object_ids
    keep = [c for c in np.unique(cats) if len(np.unique(objs[cats == c])) >= 2]
    if len(keep) < 2:
        return None
    mask = np.isin(cats, keep)
    correct = np.full(len(cats), np.nan)
    correct[mask] = probe_predictions(features[mask], cats[mask], objs[mask]) == cats[mask]
    return correct


def evaluate_features(features: np.ndarray, ev: EvalData, probe: bool = True) -> dict:
    scores = query_scores(features, ev.object_ids, ev.categories)
    return summarise(scores, ev.object_ids, _probe_correct(features, ev) if probe else None)


def average_methods(results: list[dict]) -> dict:
    """Several runs of one method (random-init seeds, training seeds) as one: per-object scores
    averaged, then summarised with intervals like a single method; the spread of the runs' own
    figures is kept under "runs"."""
    objects_n = results[0]["n_objects"]
    po = {
        level: {
            m: np.nanmean([r["per_object"][level][m] for r in results], axis=0)
            for m in results[0]["per_object"][level]
        }
        for level in LEVELS
    }
    res: dict = {
        "n_objects": objects_n,
        "n_queries": results[0]["n_queries"],
        "n_runs": len(results),
        "per_object": {},
        "intervals": {},
    }
    for level in LEVELS:
        res[level], res["intervals"][level], res["per_object"][level] = {}, {}, {}
        for m, v in po[level].items():
            mean, lo, hi = bootstrap_mean(v)
            res[level][m], res["intervals"][level][m], res["per_object"][level][m] = (
                mean,
                [lo, hi],
                v.tolist(),
            )
    probes = [
        r["linear_probe_accuracy"] for r in results if r.get("linear_probe_accuracy") is not None
    ]
    res["linear_probe_accuracy"] = float(np.mean(probes)) if probes else None
    res["runs"] = [{level: {m: r[level][m] for m in r[level]} for level in LEVELS} for r in results]
    return res


# The colour shift of the colour-shift protocols (the validation views' here, the transfer set's in
# curiosity.workers.transfer): hue, saturation and brightness changed per image, by its own draw
SHIFT_SEED = 29
HUE_RANGE = 180  # OpenCV's hue units (a full turn): any hue may become any other
SATURATION = (0.5, 1.5)
BRIGHTNESS = (0.6, 1.4)


def colour_shift(images: np.ndarray, seed: int = SHIFT_SEED) -> np.ndarray:
    """Each image i with its own hue turn, saturation and brightness factors, drawn from (seed, i):
    the same i gets the same shift whatever else is shifted with it."""
    out = np.empty_like(images)
    for i, img in enumerate(images):
        rng = np.random.default_rng([seed, i])
        out[i] = shift_colour(
            img, rng.uniform(0, HUE_RANGE), rng.uniform(*SATURATION), rng.uniform(*BRIGHTNESS)
        )
    return out


def validation_per_object(model: CuriousNet, validation: TrainingData) -> dict[str, np.ndarray]:
    """Instance retrieval on the validation objects' views (training-split objects held out of
    training; each views interaction is one instance), per validation object: what recipes and
    checkpoints are chosen on, and what two recipes are paired by. `_colour_shift` figures: the
    same with every view's colour shifted by its own draw (colour_shift), what colour robustness
    (TrainConfig.colour_jitter) is chosen on."""
    if validation.identity_images is None or len(np.unique(validation.identity_groups)) < 2:
        return {}
    groups = validation.identity_groups
    objects, out = np.unique(groups), {}
    for suffix, images in (
        ("", validation.identity_images),
        ("_colour_shift", colour_shift(validation.identity_images)),
    ):
        inst = query_scores(embed(model, images), groups, np.zeros_like(groups), ks=(1,))[
            "instance"
        ]
        out |= {
            f"instance_{m}{suffix}": per_object(inst[m], groups, objects)
            for m in ("recall@1", "mAP")
        }
    return out


def validation_means(per_object: dict[str, np.ndarray]) -> dict:
    """`validation_per_object`'s figures as their means over the validation objects."""
    return {k: float(np.nanmean(v)) for k, v in per_object.items()}


def validation_retrieval(model: CuriousNet, validation: TrainingData) -> dict:
    """What a job stores: the means of `validation_per_object`."""
    return validation_means(validation_per_object(model, validation))


# ---------------------------------------------------------------- heads


@torch.no_grad()
def grasp_probabilities(
    model: CuriousNet,
    patches: np.ndarray,
    bins: np.ndarray | None = None,
    batch: int = 64,
    student: bool = False,
) -> np.ndarray:
    """(N, 18) p(success) of each patch per angle bin, or (N,) at `bins` (one bin a patch: a turned
    head then turns each patch once instead of 18 times). `student`: the
    distilled head's, one pass."""
    model.eval()
    out = []
    for i in range(0, len(patches), batch):
        x = to_tensor(patches[i : i + batch])
        if student:
            p = model.student_map(x)[:, :, 0, 0].numpy()
            out.append(p if bins is None else p[np.arange(len(p)), bins[i : i + batch]])
        elif bins is None:
            out.append(model.grasp_map(x)[:, :, 0, 0].numpy())
        else:
            out.append(
                model.grasp_at(
                    x, torch.from_numpy(np.asarray(bins[i : i + batch], np.int64))
                ).numpy()
            )
    return np.concatenate(out)


def grasp_prior(stats: dict) -> float:
    """The training grasps' success rate stored with a model
    (curiosity.workers.data.arrays.target_stats); 0.5 for models stored before it was."""
    return float(stats.get("grasp_success_rate", 0.5))


def grasp_metrics(p_executed: np.ndarray, success: np.ndarray, prior: float = 0.5) -> dict:
    """Accuracy says "success" where p > 0.5 (what maximises it, against the majority class);
    balanced accuracy where p > `prior`, the training grasps' success rate: for a head that
    estimates P(success), that is the rule that maximises balanced accuracy (both classes weighed
    alike is the same as a 50% prior), and with most grasps failing 0.5 would call almost none a
    success. AUC needs no threshold."""
    y = success.astype(bool)
    pred = p_executed > 0.5
    out = {
        "grasp_accuracy": float((pred == y).mean()),
        "grasp_majority_baseline": float(max(y.mean(), 1 - y.mean())),
        "grasp_n": int(len(y)),
        "grasp_success_rate": float(y.mean()),
    }
    if y.all() or not y.any():
        out["grasp_balanced_accuracy"] = out["grasp_auc"] = None
        return out
    called = p_executed > prior
    out["grasp_balanced_accuracy"] = float((called[y].mean() + (~called[~y]).mean()) / 2)
    out["grasp_auc"] = float(roc_auc_score(y, p_executed))
    return out


@torch.no_grad()
def head_metrics(model: CuriousNet, tasks: TrainingData, stats: dict, batch: int = 64) -> dict:
    model.eval()
    out = {}
    if tasks.grasp_patches is not None and len(tasks.grasp_patches):
        p = grasp_probabilities(model, tasks.grasp_patches, tasks.grasp_bins, batch)
        out.update(grasp_metrics(p, tasks.grasp_success, grasp_prior(stats)))
    pokes = (
        None
        if tasks.poke_targets is None
        else poke_target(np.asarray(tasks.poke_targets), model.cfg.poke_target)
    )
    for name, imgs, imgs2, target in (
        ("push", tasks.push_before, tasks.push_after, tasks.push_actions),
        ("poke", tasks.poke_images, None, pokes),
    ):
        if imgs is None or not len(imgs) or f"{name}_mean" not in stats:
            continue
        pred = np.concatenate(
            [
                model(
                    to_tensor(imgs[i : i + batch]),
                    None if imgs2 is None else to_tensor(imgs2[i : i + batch]),
                    task=name,
                )[name].numpy()
                for i in range(0, len(imgs), batch)
            ]
        )
        z = standardise(target, stats, name)
        out[f"{name}_mse_std"] = float(((pred - z) ** 2).mean())  # 1.0 = predicting the mean
        raw = pred * np.asarray(stats[f"{name}_std"]) + np.asarray(stats[f"{name}_mean"])
        rmse = np.sqrt(((raw - target) ** 2).mean(0)).tolist()
        if name == "poke" and model.cfg.poke_target == "log_slope":
            out["poke_log_slope_rmse"] = rmse[0]  # a factor of exp(rmse) on the stiffness
        else:
            out[f"{name}_rmse"] = rmse
    return out


def _grouped_draws(groups: np.ndarray | None, n: int, boot: int, seed: int = 0):
    """Index arrays of bootstrap resamples: whole groups (objects) drawn with replacement, or single
    items where no groups are known."""
    rng = np.random.default_rng(seed)
    if groups is None:
        for _ in range(boot):
            yield rng.integers(0, n, n)
        return
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    for _ in range(boot):
        yield np.concatenate([members[j] for j in rng.integers(0, len(members), len(members))])


def _auc(p: np.ndarray, y: np.ndarray) -> float:
    return float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else float("nan")


def paired_auc_diff(
    p_a: np.ndarray,
    p_b: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray | None,
    boot: int = BOOTSTRAP,
) -> dict:
    """AUC(a) - AUC(b) on the same grasps, with its 95% interval from the same resamples of
    objects (`groups`; grasps where those are unknown) for both, and the verdict."""
    diffs = np.array(
        [_auc(p_a[i], y[i]) - _auc(p_b[i], y[i]) for i in _grouped_draws(groups, len(y), boot)]
    )
    diffs = diffs[~np.isnan(diffs)]
    a = (1 - CONFIDENCE) / 2
    lo, hi = (
        (float(np.quantile(diffs, a)), float(np.quantile(diffs, 1 - a)))
        if len(diffs)
        else (float("nan"),) * 2
    )
    return {"diff": _auc(p_a, y) - _auc(p_b, y), "low": lo, "high": hi, "verdict": verdict(lo, hi)}


def against_source(
    model: CuriousNet, source: CuriousNet, tasks: TrainingData, boot: int = BOOTSTRAP
) -> dict | None:
    """A fine-tuned model's grasp head against the model it started from, on the same validation
    grasps at their executed angles: the paired AUC difference (this one's minus the source's)
    with its interval resampling objects. None without grasps of both outcomes."""
    if tasks.grasp_patches is None or not len(tasks.grasp_patches):
        return None
    y, bins = np.asarray(tasks.grasp_success).astype(bool), np.asarray(tasks.grasp_bins)
    if not 0 < y.sum() < len(y):
        return None
    mine, theirs = (
        grasp_probabilities(model, tasks.grasp_patches, bins),
        grasp_probabilities(source, tasks.grasp_patches, bins),
    )
    return {
        **paired_auc_diff(mine, theirs, y, tasks.grasp_objects, boot),
        "n": int(len(y)),
        "resampled": "objects" if tasks.grasp_objects is not None else "grasps",
    }


# grasps on which distilled_metrics compares the student's 18 angles with its teacher's
AGREEMENT_PATCHES = 64


def distilled_metrics(
    model: CuriousNet, tasks: TrainingData, stats: dict, boot: int = BOOTSTRAP
) -> dict | None:
    """The served (distilled) grasp head beside its teacher on grasps no training saw: each one's
    figures at the executed angle (grasp_metrics), the paired difference of their AUCs with its 95%
    interval (resampling objects, `grasp_objects`, or grasps where those are unknown), and how alike
    their 18-angle answers are: the mean |p_student - p_teacher| and how often the student's best
    angle is the teacher's (or a bin beside it), on the first AGREEMENT_PATCHES grasps (the
    teacher's 18 angles cost 72 passes a patch; the AUCs need only the executed angle). None
    without grasps."""
    if tasks.grasp_patches is None or not len(tasks.grasp_patches):
        return None
    prior, y = grasp_prior(stats), np.asarray(tasks.grasp_success).astype(bool)
    bins = np.asarray(tasks.grasp_bins)
    student = grasp_probabilities(model, tasks.grasp_patches, student=True)
    pt, ps = grasp_probabilities(model, tasks.grasp_patches, bins), student[np.arange(len(y)), bins]
    few = slice(0, AGREEMENT_PATCHES)
    teacher, student = grasp_probabilities(model, tasks.grasp_patches[few]), student[few]
    off = np.abs(student.argmax(1) - teacher.argmax(1))
    return {
        "teacher": grasp_metrics(pt, y, prior),
        "student": grasp_metrics(ps, y, prior),
        "auc_diff": paired_auc_diff(ps, pt, y, tasks.grasp_objects, boot),
        "map_mean_abs_diff": float(np.abs(student - teacher).mean()),
        "best_angle_same": float((off == 0).mean()),
        "best_angle_within_one_bin": float((np.minimum(off, student.shape[1] - off) <= 1).mean()),
        "agreement_n": int(len(teacher)),
        "resampled": "objects" if tasks.grasp_objects is not None else "grasps",
    }


# ---------------------------------------------------------------- descriptors without learning


def colour_histogram(images: np.ndarray, bins: int = 8) -> np.ndarray:
    """Joint RGB histogram (bins^3), L1-normalised, square-rooted (Hellinger, so cosine is fair)."""
    q = (images.reshape(len(images), -1, 3).astype(np.int64) * bins) // 256
    codes = q[..., 0] * bins * bins + q[..., 1] * bins + q[..., 2]
    h = np.stack([np.bincount(c, minlength=bins**3) for c in codes]).astype(np.float64)
    return np.sqrt(h / h.sum(1, keepdims=True))


def thumbnail(images: np.ndarray, size: int = 8) -> np.ndarray:
    """The image shrunk to size x size RGB, centred per image: what a network that only sees layout
    and colour would give."""
    t = np.stack(
        [cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in images]
    ).astype(np.float64)
    t = t.reshape(len(images), -1)
    return t - t.mean(1, keepdims=True)


# ---------------------------------------------------------------- whole evaluations


def evaluate_model(model: CuriousNet, ev: EvalData, stats: dict | None = None) -> dict:
    res = evaluate_features(embed(model, ev.images), ev)
    if ev.tasks is not None and stats is not None:
        res["heads"] = head_metrics(model, ev.tasks, stats)
    return res


def evaluate_baselines(cfg: TrainConfig, ev: EvalData) -> dict:
    """The random-init root (RANDOM_SEEDS inits of the same config, averaged), the colour histogram
    and the 8x8 thumbnail."""
    randoms = [
        evaluate_features(embed(build_model(cfg, seed=s), ev.images), ev) for s in RANDOM_SEEDS
    ]
    return {
        "random_init": average_methods(randoms),
        "colour_histogram": evaluate_features(colour_histogram(ev.images), ev),
        "thumbnail": evaluate_features(thumbnail(ev.images), ev),
    }


def comparisons(metrics: dict, method: str = "ours") -> dict:
    """Paired comparisons of `method` against every other method in `metrics` that
    has per-object scores."""
    ours = metrics[method]
    return {
        name: compare(ours, other)
        for name, other in metrics.items()
        if name != method and isinstance(other, dict) and "per_object" in other
    }


def headline(comparison: dict, baseline_label: str) -> str:
    """One sentence per baseline, in words: beats / loses / inside the noise, with the figures."""
    parts = []
    for level, metric in HEADLINE:
        c = comparison[level][metric]
        if c["verdict"] == "not computed":
            parts.append(f"{level} {metric}: not computed (too few held-out objects to resample)")
        else:
            parts.append(
                f"{level} {metric} {c['diff']:+.3f} [{c['low']:+.3f}, {c['high']:+.3f}]: "
                f"{c['verdict']}"
            )
    return f"against {baseline_label}: " + "; ".join(parts)


def model_metrics(
    model: CuriousNet,
    cfg: TrainConfig,
    stats: dict,
    ev: EvalData | None,
    validation: TrainingData | None = None,
) -> dict:
    """Everything a model row stores: ours and the baselines on the held-out objects with intervals,
    the paired comparisons and their verdicts in words, validation retrieval and heads; which
    held-out records the figures are of (`eval_fingerprint`)."""
    metrics: dict = {}
    if ev is not None:
        if ev.fingerprint:
            metrics["eval_fingerprint"] = ev.fingerprint
        metrics["ours"] = evaluate_model(model, ev, stats)
        metrics.update(evaluate_baselines(cfg, ev))
        metrics["comparisons"] = comparisons(metrics)
        metrics["verdicts"] = {
            name: headline(c, BASELINE_LABELS.get(name, name))
            for name, c in metrics["comparisons"].items()
        }
    if validation is not None:
        counts = validation.counts()
        if counts["identity"]:
            metrics["validation_retrieval"] = validation_retrieval(model, validation)
        if counts["grasp"] or counts["push"] or counts["poke"]:
            metrics["validation_heads"] = head_metrics(model, validation, stats)
    if "grasp_student" in model.heads and distills(cfg):
        # the head the export serves, beside the teacher whose figures are the rest of these metrics
        sets = {"validation": validation, "held_out": ev.tasks if ev is not None else None}
        found = {
            name: distilled_metrics(model, tasks, stats)
            for name, tasks in sets.items()
            if tasks is not None
        }
        metrics["grasp_distilled"] = {
            "teacher": {"grasp_angles": cfg.grasp_angles, "grasp_symmetric": cfg.grasp_symmetric},
            "steps": cfg.grasp_distill_steps,
            **{name: m for name, m in found.items() if m is not None},
        }
    return metrics


BASELINE_LABELS = {
    "random_init": "the random-init root",
    "colour_histogram": "a colour histogram",
    "thumbnail": "an 8x8 thumbnail",
}
