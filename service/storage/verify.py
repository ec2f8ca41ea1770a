"""Checking the blob store against the database (`curiosity blobs verify`): every blob that a
record, job or model names (`sweep.referenced`), or a sample of them, is read and hashed; each one
missing or corrupt is reported with the records and models that name it. Reads go side by side
(S3 is bound by round trips)."""

import random
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from curiosity.service.storage.blobs import BlobStore, MissingBlob, sha256_hex
from curiosity.service.storage.sweep import referenced
from curiosity.service.storage.tables import (
    GalleryAddition,
    Interaction,
    InteractionImage,
    Job,
    TrainedModel,
)

MISSING, CORRUPT = "missing", "corrupt"


@dataclass
class Finding:
    key: str
    problem: str  # missing | corrupt
    records: list[str] = field(default_factory=list)  # ids of the records that name it
    others: list[str] = field(
        default_factory=list
    )  # "model <id> (embed.onnx)", "job <id> (checkpoint)", ...


def keys_to_check(session: Session, sample: int | None = None) -> tuple[list[str], int]:
    """The keys to read (all the database names, or `sample` of them at random)
    and how many it names."""
    keys = sorted(referenced(session))
    if sample is not None and sample < len(keys):
        return sorted(random.sample(keys, sample)), len(keys)
    return keys, len(keys)


def _problem(blobs: BlobStore, key: str) -> str | None:
    try:
        return None if sha256_hex(blobs.read(key)) == key else CORRUPT
    except MissingBlob:
        return MISSING


def check(
    blobs: BlobStore, keys: list[str], on_checked: Callable[[], None] = lambda: None
) -> dict[str, str]:
    """The problem of each key that has one (missing or corrupt). A store that
    does not answer raises."""
    found = {}
    with ThreadPoolExecutor(8) as pool:
        for key, problem in zip(keys, pool.map(lambda k: _problem(blobs, k), keys)):
            if problem:
                found[key] = problem
            on_checked()
    return found


def findings(session: Session, problems: dict[str, str]) -> list[Finding]:
    """Each problem with what names its blob."""
    out = {key: Finding(key, problem) for key, problem in sorted(problems.items())}
    keys = list(out)
    for start in range(0, len(keys), 500):
        chunk = keys[start : start + 500]
        links = (
            select(InteractionImage.sha256, Interaction.id)
            .join(Interaction, Interaction.seq == InteractionImage.interaction_seq)
            .where(InteractionImage.sha256.in_(chunk))
            .order_by(Interaction.seq)
        )
        for key, record_id in session.execute(links):
            out[key].records.append(record_id)
        for checkpoint, job_id in session.execute(
            select(Job.checkpoint, Job.id).where(Job.checkpoint.in_(chunk))
        ):
            assert checkpoint is not None  # one of `chunk`
            out[checkpoint].others.append(f"job {job_id} (checkpoint)")
        for model_id, vectors, rows in session.execute(
            select(GalleryAddition.model_id, GalleryAddition.vectors, GalleryAddition.rows).where(
                or_(GalleryAddition.vectors.in_(chunk), GalleryAddition.rows.in_(chunk))
            )
        ):
            for key in {vectors, rows} & set(chunk):
                out[key].others.append(f"model {model_id} (gallery addition)")
    for model_id, checkpoint, artifacts, gallery in session.execute(
        select(
            TrainedModel.id, TrainedModel.checkpoint, TrainedModel.artifacts, TrainedModel.gallery
        )
    ):
        named = {
            "checkpoint": checkpoint,
            **(artifacts or {}),
            "retrieval index": (gallery or {}).get("index"),
            "gallery rows": (gallery or {}).get("rows"),
        }
        for what, key in named.items():
            if key in out:
                out[key].others.append(f"model {model_id} ({what})")
    return list(out.values())


def counts(checked: int, stored: int, found: list[Finding]) -> dict:
    """The summary: blobs the database names, read, intact, missing, corrupt;
    records naming a bad one."""
    missing = sum(f.problem == MISSING for f in found)
    return {
        "stored": stored,
        "checked": checked,
        "intact": checked - len(found),
        "missing": missing,
        "corrupt": len(found) - missing,
        "records": len({r for f in found for r in f.records}),
    }
