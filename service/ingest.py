"""Storing interaction records, exactly once and whole: the domain function both transports call.

Order of work for a batch: validate everything, write the blobs (create-once, content-addressed),
then one transaction in which each record is a savepoint: its robot, object, blob rows, the record
and its image links. A record is committed whole or not at all; a crash before the commit leaves
only unreferenced blobs, which `curiosity blobs sweep` removes."""

from dataclasses import dataclass, field

from sqlalchemy import Table, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service import metrics
from service.blobs import BlobStore, sha256_hex
from service.errors import ProblemError
from service.images import ImageInfo, inspect_image
from service.models import Blob, Interaction, InteractionImage, Object, Robot
from service.records import RecordIn, angle_bin, check_images, content_hash, fit_poke_line, utc

CREATED, DUPLICATE, CONFLICT, INVALID = "created", "duplicate", "conflict", "invalid"


@dataclass
class ImagePart:
    role: str
    data: bytes
    info: ImageInfo | None = None
    sha256: str = ""


@dataclass
class Submission:
    """One record as a transport received it: the parsed record (or the error that parsing raised)
    and its image parts."""

    record: RecordIn | None
    images: list[ImagePart] = field(default_factory=list)
    error: ProblemError | None = None


@dataclass
class Outcome:
    id: str
    status: str
    error: ProblemError | None = None


def _prepare(sub: Submission) -> None:
    """Check a submission's images; sets `error` instead of raising, so a batch goes on."""
    if sub.error is not None:
        return
    try:
        check_images(sub.record, [p.role for p in sub.images])
        counts: dict[str, int] = {}
        for part in sub.images:
            n = counts[part.role] = counts.get(part.role, 0) + 1
            part.info = inspect_image(part.data, part.role if n == 1 else f"{part.role}[{n - 1}]")
            part.sha256 = sha256_hex(part.data)
    except ProblemError as e:
        sub.error = e


def _insert_ignore(session: Session, table: Table, rows: list[dict]) -> None:
    if not rows:
        return
    dialect = postgresql if session.get_bind().dialect.name == "postgresql" else sqlite
    session.execute(dialect.insert(table).values(rows).on_conflict_do_nothing())


def _interaction_row(record: RecordIn, digest: str) -> dict:
    row = dict(
        id=str(record.id),
        kind=record.kind,
        robot_id=record.robot_id,
        object_id=record.object_id,
        captured_at=utc(record.captured_at),
        meta=record.meta,
        content_hash=digest,
    )
    if record.grasp:
        row.update(record.grasp.model_dump(), angle_bin=angle_bin(record.grasp.theta_deg))
    if record.push:
        row.update(record.push.model_dump())
    if record.poke:
        slope, intercept = fit_poke_line(record.poke.series)
        row.update(poke_series=[list(p) for p in record.poke.series], poke_slope=slope, poke_intercept=intercept)
    return row


def _existing(session: Session, ids: list[str]) -> dict[str, str]:
    if not ids:
        return {}
    rows = session.execute(select(Interaction.id, Interaction.content_hash).where(Interaction.id.in_(ids)))
    return dict(rows.all())


def _replay_status(stored_hash: str, digest: str) -> str:
    return DUPLICATE if stored_hash == digest else CONFLICT


def ingest(session: Session, blobs: BlobStore, submissions: list[Submission]) -> list[Outcome]:
    """Store each valid, new submission; one outcome each, in order. Commits its own transaction."""
    for sub in submissions:
        _prepare(sub)
    pending: list[tuple[int, Submission, str]] = []
    outcomes: list[Outcome | None] = [None] * len(submissions)
    for i, sub in enumerate(submissions):
        if sub.error is not None:
            rid = str(sub.record.id) if sub.record else ""
            outcomes[i] = Outcome(rid, INVALID, sub.error)
        else:
            digest = content_hash(sub.record, [(p.role, p.sha256) for p in sub.images])
            pending.append((i, sub, digest))

    # Replays answer without touching the blob store. A read transaction of its own: SQLite's
    # write lock is then taken by the first write below and waited for, not refused.
    stored = _existing(session, [str(sub.record.id) for _, sub, _ in pending])
    session.rollback()
    fresh = []
    for i, sub, digest in pending:
        rid = str(sub.record.id)
        if rid in stored:
            outcomes[i] = Outcome(rid, _replay_status(stored[rid], digest))
        else:
            fresh.append((i, sub, digest))

    for _, sub, _ in fresh:
        for part in sub.images:
            blobs.put(part.sha256, part.data)

    if fresh:
        for i, sub, digest in fresh:
            outcomes[i] = _store_one(session, sub, digest)
        session.commit()
    for sub, outcome in zip(submissions, outcomes):
        metrics.RECORDS.labels(kind=sub.record.kind if sub.record else "unknown", status=outcome.status).inc()
    return outcomes


def _store_one(session: Session, sub: Submission, digest: str) -> Outcome:
    record = sub.record
    rid = str(record.id)
    _insert_ignore(session, Robot.__table__, [{"id": record.robot_id}])
    if record.object_id:
        _insert_ignore(session, Object.__table__, [{"id": record.object_id}])
    blob_rows = {
        p.sha256: dict(sha256=p.sha256, size=len(p.data), content_type=p.info.content_type,
                       width=p.info.width, height=p.info.height)
        for p in sub.images
    }
    _insert_ignore(session, Blob.__table__, list(blob_rows.values()))
    savepoint = session.begin_nested()
    try:
        seq = session.execute(
            Interaction.__table__.insert().values(_interaction_row(record, digest)).returning(Interaction.seq)
        ).scalar_one()
    except IntegrityError:
        # the same id arrived concurrently (or earlier in this batch): it is a replay or a conflict
        savepoint.rollback()
        stored = _existing(session, [rid])[rid]
        return Outcome(rid, _replay_status(stored, digest))
    session.execute(
        InteractionImage.__table__.insert(),
        [dict(interaction_seq=seq, position=n, role=p.role, sha256=p.sha256) for n, p in enumerate(sub.images)],
    )
    savepoint.commit()
    return Outcome(rid, CREATED)
