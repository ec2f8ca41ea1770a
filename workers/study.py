"""A study's table (the paper's Tables 1-3 on our world), compiled by the worker
whose job ends last.

Each variant ran once per training seed. A variant's figures average its seeds' per-object scores
(curiosity.workers.evaluate.average_methods), so its interval covers objects, and the runs' own
spread is kept; the random-init root is itself the mean of several inits. Every variant is compared,
paired on the same held-out images, with the random-init root, and "all tasks" with identity only
and the auto-encoder (the paper's ordering); each comparison says in words whether it beats, loses
or is inside the noise.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy.orm import Session

from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs import studies
from curiosity.service.storage.tables import Job, Study, TrainedModel
from curiosity.workers.evaluate import HEADLINE, average_methods, compare

BASELINES = {
    "random_init": "random-init root",
    "colour_histogram": "colour histogram",
    "thumbnail": "8x8 thumbnail",
}
AGAINST_ALL = ("identity_only", "autoencoder")  # all tasks must beat these (the paper's ordering)


def _fmt(value: float | None, interval=None) -> str | None:
    if value is None:
        return None
    return (
        f"{value:.3f}"
        if interval is None
        else f"{value:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"
    )


def _row(label: str, m: dict, n_seeds: int | None = None) -> dict:
    row: dict = {"method": label, "seeds": n_seeds}
    for level, metric in (
        ("instance", "recall@1"),
        ("instance", "recall@5"),
        ("instance", "mAP"),
        ("category", "recall@1"),
        ("category", "mAP"),
    ):
        row[f"{level[:4]}_{metric}"] = _fmt(m[level][metric], m["intervals"][level][metric])
    row["linear_probe"] = _fmt(m.get("linear_probe_accuracy"))
    return row


def _versus(c: dict) -> str:
    return "; ".join(
        f"{level[:4]} {metric} {c[level][metric]['diff']:+.3f} [{c[level][metric]['low']:+.3f}, "
        f"{c[level][metric]['high']:+.3f}] {c[level][metric]['verdict']}"
        for level, metric in HEADLINE
    )


def compile_table(variants: dict[str, list[TrainedModel]]) -> dict:
    """{variant: its models (one per seed)} -> {"rows", "comparisons"}."""
    merged, heads, base_from = {}, {}, None
    for variant, models in variants.items():
        ours = [m.metrics["ours"] for m in models if m.metrics.get("ours")]
        if not ours:
            continue
        merged[variant] = average_methods(ours)
        vh = [m.metrics.get("validation_heads", {}) for m in models]
        heads[variant] = {
            k: float(np.mean([h[k] for h in vh]))
            for k in ("grasp_balanced_accuracy", "grasp_auc")
            if all(h.get(k) is not None for h in vh)
        }
        base_from = base_from or models[0]
    rows, comparisons = [], {}
    for variant, m in merged.items():
        row = _row(variant, m, m["n_runs"])
        if "random_init" in base_from.metrics:
            c = compare(m, base_from.metrics["random_init"])
            comparisons[f"{variant} vs random_init"] = c
            row["vs_random_init"] = _versus(c)
        row.update({k: _fmt(v) for k, v in heads[variant].items()})
        rows.append(row)
    for other in AGAINST_ALL:
        if "all_tasks" in merged and other in merged:
            comparisons[f"all_tasks vs {other}"] = compare(merged["all_tasks"], merged[other])
    if base_from is not None:
        for key, label in BASELINES.items():
            if key in base_from.metrics:
                rows.append(
                    _row(label, base_from.metrics[key], base_from.metrics[key].get("n_runs"))
                )
    sentences = [f"{name}: {_versus(c)}" for name, c in comparisons.items()]
    n = next(iter(merged.values()), {})
    return {
        "rows": rows,
        "comparisons": sentences,
        "n_objects": n.get("n_objects"),
        "n_queries": n.get("n_queries"),
    }


def compile_if_complete(session: Session, study_id: str) -> bool:
    """Called by each study job as it ends: the last one writes the table. Idempotent."""
    study = session.get(Study, study_id)
    if study is None:
        return False
    rows = {key: session.get(Job, job_id) for key, job_id in study.jobs.items()}
    if any(j.status not in jobs.TERMINAL for j in rows.values()):
        return False
    by_variant: dict[str, list[TrainedModel]] = {}
    failed = []
    for key, job in rows.items():
        model = session.get(TrainedModel, job.model_id) if job.model_id else None
        if model is None or not model.metrics.get("ours"):
            failed.append({"method": key, "status": job.status, "error": job.error})
            continue
        by_variant.setdefault(studies.variant_of(key), []).append(model)
    table = compile_table(by_variant)
    table["rows"] += failed
    study.table = table
    study.markdown, study.csv = studies.to_markdown(table), studies.to_csv(table["rows"])
    for models in by_variant.values():
        for model in models:
            model.metrics = {
                **model.metrics,
                "study": {
                    "id": study.id,
                    "rows": table["rows"],
                    "comparisons": table["comparisons"],
                },
            }
    session.commit()
    return True
