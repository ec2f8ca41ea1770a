"""Evaluation as in paper Section 4, on held-out objects (workers.data.EvalData).

- retrieval: fc7 + cosine; queries are the images with view == query_view, the gallery every other
  image; instance recall@k = a top-k gallery image shows the query's object, category recall@k
  = one shows its category.
- linear probe: logistic regression on frozen, standardised features predicting the category,
  cross-validated with whole objects held out (StratifiedGroupKFold), so it measures categories
  of unseen instances (the UW RGB-D leave-instance-out protocol in spirit).
- heads: held-out grasp accuracy (p(success) > 0.5 at the executed bin) and push/poke MSE in
  standardised units plus RMSE in the targets' own units.
- baselines the same way: random-init root (`build_model` untrained) and a colour histogram.
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import StratifiedGroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from workers.data import EvalData, TrainingData, standardise, to_tensor
from workers.network import CuriousNet, build_model

KS = (1, 5, 10, 20)


@torch.no_grad()
def embed(model: CuriousNet, images: np.ndarray, batch: int = 64) -> np.ndarray:
    model.eval()
    return np.concatenate([model(to_tensor(images[i : i + batch]))["fc7"].numpy()
                           for i in range(0, len(images), batch)])


def recall_at_k(features: np.ndarray, labels: np.ndarray, query: np.ndarray, ks=KS) -> dict[str, float]:
    """Cosine retrieval: queries = features[query], gallery = features[~query]; a hit at k when one
    of the k nearest gallery items has the query's label."""
    f = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    q, g = f[query], f[~query]
    order = np.argsort(-(q @ g.T), axis=1, kind="stable")
    match = labels[~query][order] == labels[query][:, None]
    return {f"recall@{k}": float(match[:, :k].any(1).mean()) for k in ks}


def linear_probe(features: np.ndarray, categories: np.ndarray, groups: np.ndarray, seed: int = 0) -> float:
    """Mean accuracy over folds that hold out whole objects."""
    per_cat = [len(np.unique(groups[categories == c])) for c in np.unique(categories)]
    n_splits = min(5, min(per_cat))
    if n_splits < 2:
        raise ValueError("eval data: linear probe needs >= 2 objects per category")
    accs = []
    for tr, te in StratifiedGroupKFold(n_splits, shuffle=True, random_state=seed).split(features, categories, groups):
        clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, C=0.1))
        clf.fit(features[tr], categories[tr])
        accs.append(float((clf.predict(features[te]) == categories[te]).mean()))
    return float(np.mean(accs))


def _probe(features: np.ndarray, ev: EvalData) -> float | None:
    """The linear probe over the categories it can be measured on (two or more held-out objects);
    None when fewer than two such categories exist (a small evaluation set)."""
    cats, objs = ev.categories, ev.object_ids
    keep = [c for c in np.unique(cats) if len(np.unique(objs[cats == c])) >= 2]
    if len(keep) < 2:
        return None
    mask = np.isin(cats, keep)
    return linear_probe(features[mask], cats[mask], objs[mask])


def evaluate_features(features: np.ndarray, ev: EvalData) -> dict:
    query = ev.views == ev.query_view
    return {
        "instance": recall_at_k(features, ev.object_ids, query),
        "category": recall_at_k(features, ev.categories, query),
        "linear_probe_accuracy": _probe(features, ev),
    }


@torch.no_grad()
def head_metrics(model: CuriousNet, tasks: TrainingData, stats: dict, batch: int = 64) -> dict:
    model.eval()
    out = {}
    if tasks.grasp_patches is not None and len(tasks.grasp_patches):
        p = np.concatenate([torch.softmax(model(to_tensor(tasks.grasp_patches[i : i + batch]), task="grasp")["grasp"],
                                          2)[:, :, 1].numpy() for i in range(0, len(tasks.grasp_patches), batch)])
        pred = p[np.arange(len(p)), tasks.grasp_bins] > 0.5
        y = tasks.grasp_success.astype(bool)
        out["grasp_accuracy"] = float((pred == y).mean())
        out["grasp_majority_baseline"] = float(max(y.mean(), 1 - y.mean()))
    for name, imgs, imgs2, target in (("push", tasks.push_before, tasks.push_after, tasks.push_actions),
                                      ("poke", tasks.poke_images, None, tasks.poke_targets)):
        if imgs is None or not len(imgs) or f"{name}_mean" not in stats:
            continue
        pred = np.concatenate([model(to_tensor(imgs[i : i + batch]),
                                     None if imgs2 is None else to_tensor(imgs2[i : i + batch]), task=name)[name].numpy()
                               for i in range(0, len(imgs), batch)])
        z = standardise(target, stats, name)
        out[f"{name}_mse_std"] = float(((pred - z) ** 2).mean())  # 1.0 = predicting the mean
        raw = pred * np.asarray(stats[f"{name}_std"]) + np.asarray(stats[f"{name}_mean"])
        out[f"{name}_rmse"] = np.sqrt(((raw - target) ** 2).mean(0)).tolist()
    return out


def colour_histogram(images: np.ndarray, bins: int = 8) -> np.ndarray:
    """Joint RGB histogram (bins^3), L1-normalised, square-rooted (Hellinger, so cosine is fair)."""
    q = (images.reshape(len(images), -1, 3).astype(np.int64) * bins) // 256
    codes = q[..., 0] * bins * bins + q[..., 1] * bins + q[..., 2]
    h = np.stack([np.bincount(c, minlength=bins**3) for c in codes]).astype(np.float64)
    return np.sqrt(h / h.sum(1, keepdims=True))


def evaluate_model(model: CuriousNet, ev: EvalData, stats: dict | None = None) -> dict:
    res = evaluate_features(embed(model, ev.images), ev)
    if ev.tasks is not None and stats is not None:
        res["heads"] = head_metrics(model, ev.tasks, stats)
    return res


def evaluate_baselines(cfg: dict, ev: EvalData) -> dict:
    """Random-init root (same config, untrained) and the colour-histogram descriptor."""
    return {"random_init": evaluate_features(embed(build_model(cfg), ev.images), ev),
            "colour_histogram": evaluate_features(colour_histogram(ev.images), ev)}
