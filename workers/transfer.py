"""The transfer set's evaluation: a model's fc7 on household objects from outside the world
(built by `curiosity transfer build`, curiosity.robot.sim.transfer; docs/transfer.md), measured the
way the world's held-out objects are (curiosity.workers.evaluate) under four protocols:

- `as_rendered`: every view on its varied floor is a query against every other view; the other
  views of its object are the positives (instance recall@1 and @5, average precision).
- `far_viewpoints`: the same images, but a query's gallery holds none of its own object's views
  within FAR_DEG degrees of azimuth of it: it must find its object from the other side.
- `colour_shift_varied` and `colour_shift_plain`: every image's hue turned, saturation and
  brightness scaled, each by its own draw (`colour_shift`), on the varied floors and on the plain
  grey ones (each view's two renders get the same shift). A representation that tells objects by
  their colour loses here; one that tells them by shape and print does not.

And a linear probe on categories (curiosity.workers.evaluate.probe_predictions on the varied
images), folds holding out whole shapes, so that a colour variant of a training object is never
the test. Figures are per object (the mean of its queries), with 95% intervals resampling
objects; comparisons are paired per object, against the random-init root (RANDOM_SEEDS inits,
averaged), the colour histogram and the 8x8 thumbnail on the same images. Recipes are never chosen
on these figures: they are reported only.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from curiosity.service import preprocess
from curiosity.workers.evaluate import (
    RANDOM_SEEDS,
    bootstrap_mean,
    colour_histogram,
    colour_shift,
    embed,
    paired_difference,
    per_object,
    probe_predictions,
    thumbnail,
)

PROTOCOLS = ("as_rendered", "far_viewpoints", "colour_shift_varied", "colour_shift_plain")
METRICS = ("recall@1", "recall@5", "mAP")
FAR_DEG = 90.0
BASELINES = ("random_init", "colour_histogram", "thumbnail")
UNSET = (
    "CURIOSITY_TRANSFER_SET is not set: build one with `curiosity transfer build --out PATH` "
    "and name it there"
)


class TransferSetError(ValueError):
    """A transfer set that cannot be read."""


@dataclass(frozen=True)
class TransferSet:
    varied: np.ndarray  # (N, S, S, 3) uint8
    plain: np.ndarray  # (N, S, S, 3) uint8, the same views on a plain floor
    object_ids: np.ndarray  # (N,)
    categories: np.ndarray  # (N,)
    shapes: np.ndarray  # (N,) colour variants of one model share a shape
    azimuth_deg: np.ndarray  # (N,)
    object_names: tuple[str, ...]
    category_names: tuple[str, ...]
    meta: dict
    fingerprint: str  # sha256 of the file

    @property
    def n_objects(self) -> int:
        return int(len(np.unique(self.object_ids)))


def load_transfer_set(path: Path) -> TransferSet:
    path = Path(path)
    try:
        st = path.stat()
    except OSError as e:
        raise TransferSetError(f"transfer set {path}: {e.strerror or e}") from e
    return _load(str(path), st.st_size, st.st_mtime_ns)


@lru_cache(
    maxsize=2
)  # a worker evaluates many models on one set: read it once (keyed by size and mtime)
def _load(path: str, size: int, mtime_ns: int) -> TransferSet:
    try:
        raw = Path(path).read_bytes()
        with np.load(io.BytesIO(raw), allow_pickle=False) as d:
            ts = TransferSet(
                varied=d["varied"],
                plain=d["plain"],
                object_ids=d["object_ids"],
                categories=d["categories"],
                shapes=d["shapes"],
                azimuth_deg=d["azimuth_deg"].astype(np.float64),
                object_names=tuple(str(s) for s in d["object_names"]),
                category_names=tuple(str(s) for s in d["category_names"]),
                meta=json.loads(str(d["meta"])),
                fingerprint=hashlib.sha256(raw).hexdigest(),
            )
    except (OSError, KeyError, ValueError) as e:
        raise TransferSetError(f"transfer set {path}: not a transfer set file ({e})") from e
    n = len(ts.object_ids)
    if (
        ts.varied.shape != ts.plain.shape
        or ts.varied.shape[0] != n
        or ts.varied.dtype != np.uint8
        or any(len(a) != n for a in (ts.categories, ts.shapes, ts.azimuth_deg))
    ):
        raise TransferSetError(
            f"transfer set {path}: its arrays do not agree in length, shape or type"
        )
    if ts.n_objects < 2 or np.bincount(ts.object_ids).max() < 2:
        raise TransferSetError(
            f"transfer set {path}: needs two or more objects with two or more views"
        )
    return ts


# ---------------------------------------------------------------- images


# which images each protocol queries (far_viewpoints uses the varied ones, with its own gallery)
KIND_OF = {
    "as_rendered": "varied",
    "far_viewpoints": "varied",
    "colour_shift_varied": "varied_shifted",
    "colour_shift_plain": "plain_shifted",
}


def protocol_images(ts: TransferSet, input_size: int) -> dict[str, np.ndarray]:
    """The network inputs of each image kind: varied, varied_shifted, plain_shifted."""

    def prep(images):
        return np.stack([preprocess.to_input(im, input_size) for im in images])

    return {
        "varied": prep(ts.varied),
        "varied_shifted": prep(colour_shift(ts.varied)),
        "plain_shifted": prep(colour_shift(ts.plain)),
    }


# ---------------------------------------------------------------- scores


def azimuth_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between azimuths, 0..180."""
    d = np.abs(np.asarray(a, float) - np.asarray(b, float)) % 360
    return np.minimum(d, 360 - d)


def near_views(ts: TransferSet, far_deg: float = FAR_DEG) -> np.ndarray:
    """(N, N) True where j is a view of i's object less than far_deg from it (i itself included)."""
    same = ts.object_ids[:, None] == ts.object_ids[None, :]
    return same & (azimuth_gap(ts.azimuth_deg[:, None], ts.azimuth_deg[None, :]) < far_deg)


def instance_scores(
    features: np.ndarray, object_ids: np.ndarray, excluded: np.ndarray | None = None, ks=(1, 5)
) -> dict[str, np.ndarray]:
    """Per query: hit@k for ks and average precision, every image a query against the others minus
    `excluded` ((N, N) True: j is not in i's gallery; the query itself never is). NaN for a query
    with no positive left."""
    f = features.astype(np.float64)
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    n = len(f)
    out_of_gallery = (
        np.eye(n, dtype=bool) if excluded is None else (excluded | np.eye(n, dtype=bool))
    )
    s = np.where(out_of_gallery, -np.inf, f @ f.T)
    order = np.argsort(-s, axis=1, kind="stable")
    positive = (object_ids[:, None] == object_ids[None, :]) & ~out_of_gallery
    match = np.take_along_axis(positive, order, axis=1)
    n_pos = match.sum(1)
    hits = np.cumsum(match, axis=1)
    ap = (match * hits / np.arange(1, n + 1)).sum(1) / np.maximum(n_pos, 1)
    none = n_pos == 0
    out = {f"recall@{k}": np.where(none, np.nan, match[:, :k].any(1).astype(float)) for k in ks}
    out["mAP"] = np.where(none, np.nan, ap)
    return out


def _summary(per_object: dict[str, np.ndarray]) -> dict:
    res: dict = {"per_object": {}, "intervals": {}}
    for m, po in per_object.items():
        mean, lo, hi = bootstrap_mean(np.asarray(po, float))
        res[m], res["intervals"][m], res["per_object"][m] = (
            mean,
            [lo, hi],
            np.asarray(po, float).tolist(),
        )
    return res


def probe_categories(ts: TransferSet) -> list[int]:
    """Categories the probe can be asked about: those with two or more shapes
    (folds hold shapes out)."""
    return [
        int(c)
        for c in np.unique(ts.categories)
        if len(np.unique(ts.shapes[ts.categories == c])) >= 2
    ]


def score_method(features: dict[str, np.ndarray], ts: TransferSet, probe: bool = True) -> dict:
    """One method's figures: per protocol R@1, R@5, mAP (per object, with intervals), and the
    category probe's per-object accuracy on the varied images. `features`: per image kind."""
    objects = np.unique(ts.object_ids)
    far = near_views(ts)
    res: dict = {}
    for protocol in PROTOCOLS:
        scores = instance_scores(
            features[KIND_OF[protocol]],
            ts.object_ids,
            far if protocol == "far_viewpoints" else None,
        )
        res[protocol] = _summary(
            {m: per_object(scores[m], ts.object_ids, objects) for m in METRICS}
        )
    cats = probe_categories(ts)
    if probe and len(cats) >= 2:
        mask = np.isin(ts.categories, cats)
        correct = np.full(len(ts.categories), np.nan)
        pred = probe_predictions(features["varied"][mask], ts.categories[mask], ts.shapes[mask])
        correct[mask] = pred == ts.categories[mask]
        res["probe"] = _summary({"accuracy": per_object(correct, ts.object_ids, objects)})
    return res


def _nanmean(rows: list) -> np.ndarray:
    """The mean of each column over the runs that scored it; NaN where none did (no warning)."""
    a = np.asarray(rows, float)
    n = (~np.isnan(a)).sum(0)
    return np.where(n > 0, np.nansum(a, 0) / np.maximum(n, 1), np.nan)


def average(results: list[dict]) -> dict:
    """Several runs of one method (inits, training seeds) as one: per-object figures averaged, then
    summarised again; each run's own figures are kept under "runs"."""
    out: dict = {"n_runs": len(results)}
    for protocol in results[0]:
        if protocol in ("n_runs", "runs"):
            continue
        per_object = {
            m: _nanmean([r[protocol]["per_object"][m] for r in results])
            for m in results[0][protocol]["per_object"]
        }
        out[protocol] = _summary(per_object)
    out["runs"] = [
        {
            protocol: {m: r[protocol][m] for m in r[protocol]["per_object"]}
            for protocol in r
            if protocol not in ("n_runs", "runs")
        }
        for r in results
    ]
    return out


def compare(a: dict, b: dict) -> dict:
    """a - b per protocol and metric, paired by object: {diff, low, high, verdict}."""
    out: dict = {}
    for protocol in a:
        if (
            protocol not in b
            or not isinstance(a[protocol], dict)
            or "per_object" not in a[protocol]
        ):
            continue
        out[protocol] = {}
        for m, va in a[protocol]["per_object"].items():
            out[protocol][m] = paired_difference(va, b[protocol]["per_object"][m])
    return out


def features_of(model, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {kind: embed(model, x) for kind, x in images.items()}


_RANDOM_SCORES: dict[
    str, dict
] = {}  # a random root's figures, by its weights and the set: each is computed once


def _random_scores(model, ts: TransferSet, images: dict[str, np.ndarray]) -> dict:
    h = hashlib.sha256(ts.fingerprint.encode())
    for name, t in sorted(model.root.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().contiguous().numpy().tobytes())
    h.update(repr(sorted((k, v.shape) for k, v in images.items())).encode())
    key = h.hexdigest()
    if key not in _RANDOM_SCORES:
        if len(_RANDOM_SCORES) >= 3 * len(RANDOM_SEEDS):
            _RANDOM_SCORES.pop(next(iter(_RANDOM_SCORES)))
        _RANDOM_SCORES[key] = score_method(features_of(model, images), ts)
    return _RANDOM_SCORES[key]


def baselines(cfg, ts: TransferSet, images: dict[str, np.ndarray] | None = None) -> dict:
    """The random-init root (RANDOM_SEEDS inits of the config's network, averaged per object), the
    colour histogram and the 8x8 thumbnail, on the same images. A random root's figures are kept
    per process by its weights: a worker evaluating many models of one network embeds them once."""
    from curiosity.workers.network import build_model

    images = protocol_images(ts, cfg.input_size) if images is None else images
    randoms = [_random_scores(build_model(cfg, seed=s), ts, images) for s in RANDOM_SEEDS]
    return {
        "random_init": average(randoms),
        "colour_histogram": score_method({k: colour_histogram(x) for k, x in images.items()}, ts),
        "thumbnail": score_method({k: thumbnail(x) for k, x in images.items()}, ts),
    }


def about(ts: TransferSet, path: Path | str) -> dict:
    return {
        "available": True,
        "path": str(path),
        "fingerprint": ts.fingerprint,
        "objects": ts.n_objects,
        "images": int(len(ts.object_ids)),
        "views_per_object": int(np.bincount(ts.object_ids).max()),
        "probe_categories": [ts.category_names[c] for c in probe_categories(ts)],
        "far_deg": FAR_DEG,
        "source": ts.meta,
    }


def evaluate(model, cfg, ts: TransferSet, path: Path | str = "") -> dict:
    """Everything a model row stores under metrics.transfer: what set it is, ours and the baselines
    per protocol with intervals, and ours against each baseline, paired, in words."""
    t0 = time.perf_counter()
    images = protocol_images(ts, cfg.input_size)
    methods = {"ours": score_method(features_of(model, images), ts), **baselines(cfg, ts, images)}
    out = {**about(ts, path), **methods}
    out["comparisons"] = {name: compare(methods["ours"], methods[name]) for name in BASELINES}
    out["verdicts"] = {name: headline(c) for name, c in out["comparisons"].items()}
    out["seconds"] = time.perf_counter() - t0
    return out


def headline(comparison: dict) -> str:
    """One line: R@1 against a baseline in every protocol, and the probe."""
    parts = [
        f"{p} R@1 {c['recall@1']['diff']:+.3f} [{c['recall@1']['low']:+.3f}, "
        f"{c['recall@1']['high']:+.3f}] {c['recall@1']['verdict']}"
        for p, c in comparison.items()
        if p in PROTOCOLS
    ]
    if "probe" in comparison:
        c = comparison["probe"]["accuracy"]
        parts.append(f"probe {c['diff']:+.3f} [{c['low']:+.3f}, {c['high']:+.3f}] {c['verdict']}")
    return "; ".join(parts)


def unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def job_metrics(model, cfg, path: Path | None) -> dict:
    """metrics.transfer of a job: the evaluation on the configured set, or why there is none (no
    set configured: nothing is read or computed; a set that cannot be read: its reason)."""
    if path is None:
        return unavailable(UNSET)
    try:
        ts = load_transfer_set(path)
    except TransferSetError as e:
        return unavailable(str(e))
    return evaluate(model, cfg, ts, path)


def table(methods: dict[str, dict], reference: str = "random_init") -> list[str]:
    """Lines for people: per protocol each method's R@1 and R@5 with intervals and, for all but the
    reference, the paired R@1 difference against it; then the probe."""
    lines = []
    for protocol in (*PROTOCOLS, "probe"):
        metrics = ("accuracy",) if protocol == "probe" else ("recall@1", "recall@5")
        lines.append(f"{protocol}:")
        for name, r in methods.items():
            if protocol not in r:
                continue
            cells = "  ".join(
                f"{m} {r[protocol][m]:.3f} [{r[protocol]['intervals'][m][0]:.3f}, "
                f"{r[protocol]['intervals'][m][1]:.3f}]"
                for m in metrics
            )
            vs = ""
            if name != reference and reference in methods and protocol in methods[reference]:
                c = compare({protocol: r[protocol]}, {protocol: methods[reference][protocol]})[
                    protocol
                ][metrics[0]]
                vs = (
                    f"  vs {reference}: {c['diff']:+.3f} [{c['low']:+.3f}, {c['high']:+.3f}] "
                    f"{c['verdict']}"
                )
            lines.append(f"  {name:18} {cells}{vs}")
    return lines
