"""Studies: the paper's Tables 1-3 as one request. Each variant is an ordinary training job on the
same stored records, once per training seed (`seeds`, default three: no claim rests on one run);
when the last of them ends, its worker compiles the comparison (workers/study.py: every variant's
figures with intervals, paired comparisons with the baselines, in words) into the study and into
each of its models, as a table, Markdown and CSV."""

import csv
import io
import uuid

from sqlalchemy.orm import Session

from curiosity.service.config import Settings
from curiosity.service.errors import InvalidInput
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs.broker import send_job
from curiosity.service.jobs.presets import PAPER_TASKS
from curiosity.service.storage.db import get_or_404
from curiosity.service.storage.tables import Job, Study

VARIANTS = {
    "all_tasks": list(PAPER_TASKS),
    "identity_only": ["identity"],
    "autoencoder": ["autoencoder"],
    **{f"except_{t}": [x for x in PAPER_TASKS if x != t] for t in PAPER_TASKS},
}
DEFAULT_SEEDS = [0, 1, 2]
MAX_SEEDS = 10


def start_study(session: Session, settings: Settings, body: dict, owner: str) -> Study:
    """Validate as POST /jobs/train does (per variant), then queue one training job per variant and
    seed, and hand them to the workers once the study that compiles them is stored. The jobs are
    `owner`'s: they count toward its queue limit, so a study that would pass it is refused (429)
    with nothing created; the study and all its jobs are stored in one transaction."""
    body = dict(body or {})
    variants = body.pop("variants", None) or list(VARIANTS)
    unknown = (  # a name that is not a string is unknown too (a dict cannot even be looked up)
        [v for v in variants if not isinstance(v, str) or v not in VARIANTS]
        if isinstance(variants, list)
        else [variants]
    )
    if unknown:
        raise InvalidInput(
            f"variants: unknown {unknown} (known: {', '.join(VARIANTS)})", field="variants"
        )
    if "tasks" in body:
        raise InvalidInput(
            "tasks: a study chooses each variant's tasks; choose `variants` instead", field="tasks"
        )
    if "head_only" in body:
        raise InvalidInput(
            "head_only: every task of a study's variant trains the root, as in the paper's table",
            field="head_only",
        )
    if "seed" in body:
        raise InvalidInput(
            "seed: a study trains every variant once per seed; give `seeds` instead", field="seed"
        )
    seeds = body.pop("seeds", None)
    seeds = DEFAULT_SEEDS if seeds is None else seeds
    if (
        not isinstance(seeds, list)
        or not 1 <= len(seeds) <= MAX_SEEDS
        or not all(type(s) is int and 0 <= s < 2**31 for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise InvalidInput(f"seeds: 1 to {MAX_SEEDS} distinct integers in [0, 2^31)", field="seeds")
    study_id = str(uuid.uuid4())
    configs = {
        job_key(v, s): jobs.parse_train_config(
            session,
            {
                **body,
                "tasks": VARIANTS[v],
                "head_only": [],
                "name": job_key(v, s),
                "seed": s,
                "evaluate": True,
            },
        )
        for v in variants
        for s in seeds
    }
    jobs.check_queue_room(
        session, owner, settings.max_queued_jobs_per_key, adding=len(configs), what="this study"
    )
    created = [
        jobs.create_job(
            session, kind="train", config={**cfg, "study_id": study_id}, owner=owner, commit=False
        )
        for cfg in configs.values()
    ]
    study = Study(
        id=study_id,
        config={**body, "variants": variants, "seeds": seeds},
        jobs={k: j.id for k, j in zip(configs, created)},
    )
    session.add(study)
    session.commit()
    for job in created:
        send_job(settings, job.id)
    return study


def get_study(session: Session, study_id: str) -> Study:
    return get_or_404(session, Study, study_id, "study")


def to_dict(session: Session, study: Study) -> dict:
    rows = {v: session.get_one(Job, job_id) for v, job_id in study.jobs.items()}
    return {
        "id": study.id,
        "config": study.config,
        "jobs": {
            v: {"id": j.id, "status": j.status, "progress": j.progress, "model_id": j.model_id}
            for v, j in rows.items()
        },
        "status": "done" if study.table else "running",
        "table": study.table,
    }


def job_key(variant: str, seed: int) -> str:
    return f"{variant}/seed{seed}"


def variant_of(key: str) -> str:
    return key.split("/", 1)[0]


def _fields(table: list[dict]) -> list[str]:
    names: list[str] = []
    for row in table:
        names += [k for k in row if k not in names]
    return names


def _cell(value) -> str:
    return f"{value:.3f}" if isinstance(value, float) else ("" if value is None else str(value))


def to_markdown(table: dict) -> str:
    """The rows as a Markdown table, then the paired comparisons in words."""
    rows = table["rows"]
    names = _fields(rows)
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(_cell(row.get(n)) for n in names) + " |" for row in rows]
    if table.get("n_objects"):
        lines += [
            "",
            f"{table['n_objects']} held-out objects, {table['n_queries']} queries (every view of "
            "each); intervals: 95%, resampling objects; [low, high] of a paired difference "
            "above 0 = beats.",
        ]
    lines += [""] + [f"- {c}" for c in table.get("comparisons", [])]
    return "\n".join(lines) + "\n"


def to_csv(table: list[dict]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=_fields(table))
    writer.writeheader()
    writer.writerows(table)
    return out.getvalue()
