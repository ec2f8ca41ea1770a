"""Studies: the paper's Tables 1-3 as one request. Each variant is an ordinary training job on the
same stored records; when the last of them ends, its worker compiles the comparison (every
variant's retrieval and probe figures, plus the random-init and colour-histogram baselines) into
the study and into each of its models, as a table, Markdown and CSV."""

import csv
import io
import uuid

from sqlalchemy.orm import Session

from service.config import Settings
from service.jobs import lifecycle as jobs
from service.jobs.broker import send_job
from service.jobs.presets import PAPER_TASKS
from service.errors import InvalidInput
from service.storage.db import get_or_404
from service.storage.tables import Job, Study, TrainedModel

VARIANTS = {
    "all_tasks": list(PAPER_TASKS),
    "identity_only": ["identity"],
    "autoencoder": ["autoencoder"],
    **{f"except_{t}": [x for x in PAPER_TASKS if x != t] for t in PAPER_TASKS},
}
BASELINES = {"random_init": "random-init root", "colour_histogram": "colour histogram"}
COLUMNS = [("instance", k) for k in (1, 5, 10, 20)] + [("category", k) for k in (1, 5, 10, 20)]


def start_study(session: Session, settings: Settings, body: dict) -> Study:
    """Validate as POST /jobs/train does (per variant), then queue one training job per variant and
    hand them to the workers once the study that compiles them is stored."""
    body = dict(body or {})
    variants = body.pop("variants", None) or list(VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS] if isinstance(variants, list) else [variants]
    if unknown:
        raise InvalidInput(f"variants: unknown {unknown} (known: {', '.join(VARIANTS)})", field="variants")
    if "tasks" in body:
        raise InvalidInput("tasks: a study chooses each variant's tasks; choose `variants` instead", field="tasks")
    study_id = str(uuid.uuid4())
    configs = {v: jobs.parse_train_config(session, {**body, "tasks": VARIANTS[v], "name": v, "evaluate": True})
               for v in variants}
    created = [jobs.create_job(session, kind="train", config={**cfg, "study_id": study_id}) for cfg in configs.values()]
    study = Study(id=study_id, config={**body, "variants": variants}, jobs={v: j.id for v, j in zip(configs, created)})
    session.add(study)
    session.commit()
    for job in created:
        send_job(settings, job.id)
    return study


def get_study(session: Session, study_id: str) -> Study:
    return get_or_404(session, Study, study_id, "study")


def to_dict(session: Session, study: Study) -> dict:
    rows = {v: session.get(Job, job_id) for v, job_id in study.jobs.items()}
    return {"id": study.id, "config": study.config,
            "jobs": {v: {"id": j.id, "status": j.status, "progress": j.progress, "model_id": j.model_id}
                     for v, j in rows.items()},
            "status": "done" if study.table else "running", "table": study.table}


def _row(label: str, m: dict) -> dict:
    row = {"method": label}
    for level, k in COLUMNS:
        row[f"{level[:4]}_R@{k}"] = m[level][f"recall@{k}"]
    row["linear_probe"] = m.get("linear_probe_accuracy")
    return row


def compile_if_complete(session: Session, study_id: str) -> bool:
    """Called by each study job as it ends: the last one writes the table. Idempotent."""
    study = session.get(Study, study_id)
    if study is None:
        return False
    rows = {v: session.get(Job, job_id) for v, job_id in study.jobs.items()}
    if any(j.status not in jobs.TERMINAL for j in rows.values()):
        return False
    table, baselines_from = [], None
    for variant, job in rows.items():
        model = session.get(TrainedModel, job.model_id) if job.model_id else None
        ours = model.metrics.get("ours") if model else None
        if ours:
            row = _row(variant, ours)
            row["grasp_accuracy"] = model.metrics.get("validation_heads", {}).get("grasp_accuracy")
            table.append(row)
            baselines_from = baselines_from or model
        else:
            table.append({"method": variant, "status": job.status, "error": job.error})
    if baselines_from is not None:
        for key, label in BASELINES.items():
            if key in baselines_from.metrics:
                table.append(_row(label, baselines_from.metrics[key]))
    study.table = {"rows": table}
    study.markdown, study.csv = to_markdown(table), to_csv(table)
    for job in rows.values():
        model = session.get(TrainedModel, job.model_id) if job.model_id else None
        if model is not None:
            model.metrics = {**model.metrics, "study": {"id": study.id, "rows": table}}
    session.commit()
    return True


def _fields(table: list[dict]) -> list[str]:
    names: list[str] = []
    for row in table:
        names += [k for k in row if k not in names]
    return names


def _cell(value) -> str:
    return f"{value:.3f}" if isinstance(value, float) else ("" if value is None else str(value))


def to_markdown(table: list[dict]) -> str:
    names = _fields(table)
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(_cell(row.get(n)) for n in names) + " |" for row in table]
    return "\n".join(lines) + "\n"


def to_csv(table: list[dict]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=_fields(table))
    writer.writeheader()
    writer.writerows(table)
    return out.getvalue()
