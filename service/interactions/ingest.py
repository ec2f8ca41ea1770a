"""Storing interaction records, exactly once and whole: the domain function both transports call.

For a batch: check every record and image, write the new blobs (create-once, content-addressed;
a blob already there is rewritten only if it holds other bytes) and make them durable with one
barrier, then one transaction for the records and their links. The blobs are held against the
orphan sweep from their write to the commit (`curiosity.service.storage.sweep`: why): on PostgreSQL
by a lock taken before the write, on SQLite by the write lock and a check that each blob is still
there before the commit. A record is committed whole or not at all; a crash before the
commit leaves only unreferenced blobs, which `curiosity blobs sweep` removes (as it does the
images of a conflicting resend). An exact replay writes no row: its blobs are there already (or
repaired) and its row is found."""

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from sqlalchemy import Table, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from curiosity.service.errors import Conflict, InternalError, ProblemError
from curiosity.service.interactions.images import ImageInfo, inspect_image
from curiosity.service.interactions.schema import (
    RecordIn,
    check_grasp_point,
    check_images,
    content_hash,
    fit_poke_line,
    loads_strict,
    parse_record,
)
from curiosity.service.preprocess import angle_bin
from curiosity.service.storage.blobs import BlobStore, sha256_hex
from curiosity.service.storage.db import Database
from curiosity.service.storage.faults import is_storage_fault
from curiosity.service.storage.sweep import hold_blobs
from curiosity.service.storage.tables import Blob, Interaction, InteractionImage, Object, Robot
from curiosity.service.timestamps import utc

log = logging.getLogger("curiosity.ingest")

CREATED, DUPLICATE, CONFLICT, INVALID = "created", "duplicate", "conflict", "invalid"
# robot and object ids known to be stored, per database (they are never deleted): a batch from
# known robots and objects skips their two inserts
_KNOWN: dict[str, set[tuple[str, str]]] = {}


@dataclass
class ImagePart:
    role: str
    data: bytes
    info: ImageInfo | None = None
    sha256: str = ""

    @property
    def inspected(self) -> ImageInfo:
        """`info`, which every image of a submission that check_submission() passed has."""
        assert self.info is not None, "an image part of a checked submission has its info"
        return self.info


@dataclass
class Submission:
    """One record as a transport received it: the parsed record (or the error that parsing raised,
    or the JSON text still to be parsed) and its image parts."""

    record: RecordIn | None
    images: list[ImagePart] = field(default_factory=list)
    error: ProblemError | None = None
    digest: str = ""  # set by check_submission(): what a replay must match
    # set by check_submission(): the interactions row, derived fields included
    row: dict | None = None
    claimed_id: str = ""  # the id as sent, for answering a record that did not parse
    record_json: str | bytes = (
        ""  # the record as sent, when `record` is None: parsed by check_submission()
    )

    @property
    def id(self) -> str:
        return str(self.record.id) if self.record else self.claimed_id

    @property
    def parsed(self) -> RecordIn:
        """`record`, which a submission that check_submission() passed has."""
        assert self.record is not None, "a checked submission has its record"
        return self.record


@dataclass
class Outcome:
    id: str
    status: str
    error: ProblemError | None = None
    kind: str = "unknown"


def record_failed(sub: "Submission", exc: BaseException) -> InternalError:
    """The answer for a record whose checks or insert raised what no check names: a 500 for that
    record alone (its chunk-mates go on); the cause goes to the log, never to the client."""
    log.error("record %s failed: %s", sub.id or "(no id)", type(exc).__name__, exc_info=exc)
    return InternalError(
        "record: it could not be stored (an internal error, logged); nothing of it was stored",
        field="record",
    )


def check_submission(sub: Submission) -> Submission:
    """Check the images against the record, hash everything and derive the row (CPU work: callers
    run it in parallel before the serial write). Sets `error` instead of raising, whatever the
    record holds, so a batch goes on."""
    if sub.error is not None or sub.digest:
        return sub
    try:
        if sub.record is None:
            sub.record = parse_record(loads_strict(sub.record_json))
        check_images(sub.record, [p.role for p in sub.images])
        counts: dict[str, int] = {}
        for part in sub.images:
            n = counts[part.role] = counts.get(part.role, 0) + 1
            part.info = inspect_image(part.data, part.role if n == 1 else f"{part.role}[{n - 1}]")
            part.sha256 = sha256_hex(part.data)
        if sub.record.grasp is not None:
            first = sub.images[0].inspected
            check_grasp_point(sub.record, first.width, first.height)
        sub.digest = content_hash(sub.record, [(p.role, p.sha256) for p in sub.images])
        sub.row = _interaction_row(sub.record, sub.digest)
    except ProblemError as e:
        sub.error = e
    except Exception as e:  # noqa: BLE001  (one record's failure is that record's answer)
        sub.error, sub.digest = record_failed(sub, e), ""
    return sub


def _insert_ignore(session: Session, table: Table, rows: list[dict]) -> None:
    if rows:
        dialect = postgresql if session.get_bind().dialect.name == "postgresql" else sqlite
        session.execute(dialect.insert(table).on_conflict_do_nothing(), rows)


def _interaction_row(record: RecordIn, digest: str) -> dict:
    row = dict.fromkeys(
        [
            "u",
            "v",
            "theta_deg",
            "success",
            "angle_bin",
            "x_start",
            "y_start",
            "x_final",
            "y_final",
            "z_height",
            "poke_series",
            "poke_slope",
            "poke_intercept",
        ]
    )
    row.update(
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
        row.update(
            poke_series=[list(p) for p in record.poke.series],
            poke_slope=slope,
            poke_intercept=intercept,
        )
    return row


def _stored_hashes(session: Session, ids: list[str]) -> dict[str, str]:
    if not ids:
        return {}
    return dict(
        session.execute(
            select(Interaction.id, Interaction.content_hash).where(Interaction.id.in_(ids))
        ).all()
    )


def _replay(stored_hash: str, sub: Submission) -> Outcome:
    """An id stored before: a duplicate if the content matches, else a conflict (409 / CONFLICT),
    with the one text both transports answer."""
    if stored_hash == sub.digest:
        return Outcome(sub.id, DUPLICATE)
    return Outcome(
        sub.id,
        CONFLICT,
        Conflict(f"id: interaction {sub.id} was stored before with other content", field="id"),
    )


def ingest(db: Database, blobs: BlobStore, submissions: list[Submission]) -> list[Outcome]:
    """Store each valid, new submission; one outcome each, in order. Commits its own transaction."""
    outcomes: dict[int, Outcome] = {}
    valid = []
    for i, sub in enumerate(map(check_submission, submissions)):
        if sub.error is not None:
            outcomes[i] = Outcome(sub.id, INVALID, sub.error)
        else:
            valid.append((i, sub))

    # Blobs first (create-once: a replay's are there already), then one transaction that tells
    # replays from new records and inserts the new ones, its blobs held against the sweep.
    images = {p.sha256: p.data for _, sub in valid for p in sub.images}
    with _written(db, blobs, images) as (session, recheck):
        stored = _stored_hashes(session, [sub.id for _, sub in valid])
        fresh: list[tuple[int, Submission]] = []
        seen: set[str] = set()
        for i, sub in valid:
            if sub.id in stored:
                outcomes[i] = _replay(stored[sub.id], sub)
            # the same id twice in one batch: the later one is a replay of the first
            elif sub.id in seen:
                first = next(s for _, s in fresh if s.id == sub.id)
                outcomes[i] = _replay(first.digest, sub)
            else:
                seen.add(sub.id)
                fresh.append((i, sub))
        if fresh:
            known = _KNOWN.setdefault(db.url, set())
            stored_now = _store(session, fresh, known)
            if recheck:
                _rewrite_swept(blobs, [sub for i, sub in fresh if stored_now[i].status == CREATED])
            outcomes |= stored_now
            session.commit()
            created = [sub for i, sub in fresh if stored_now[i].status == CREATED]
            known.update(("robot", sub.parsed.robot_id) for sub in created)
            known.update(
                ("object", sub.parsed.object_id) for sub in created if sub.parsed.object_id
            )
    result = [outcomes[i] for i in range(len(submissions))]
    for sub, outcome in zip(submissions, result):
        outcome.kind = sub.record.kind if sub.record else "unknown"
    return result


@contextmanager
def _written(
    db: Database, blobs: BlobStore, images: dict[str, bytes]
) -> Iterator[tuple[Session, bool]]:
    """`images` written, and a session whose transaction keeps the orphan sweep from them until it
    ends (curiosity.service.storage.sweep); with whether they must be checked
    again before the commit."""
    if db.url.startswith("sqlite"):
        # the lock is SQLite's write lock, taken after the writes so that store processes write
        # blobs side by side: a sweep may remove one before it, so the commit checks them
        blobs.put_many(images)
        with db.session() as session:
            yield session, True
    else:
        with db.session() as session:
            hold_blobs(session, images)  # held from before the writes, which check what is there
            blobs.put_many(images)
            yield session, False


def _rewrite_swept(blobs: BlobStore, created: list[Submission]) -> None:
    """Write again the blobs a sweep removed between their write and the lock (held now, so none
    can go before the commit)."""
    items = {p.sha256: p.data for sub in created for p in sub.images}
    gone = blobs.missing(items)
    if gone:
        log.warning(
            "%d blob(s) were swept between their write and their record's commit: written again",
            len(gone),
        )
        blobs.put_many({key: items[key] for key in gone})


def _store(
    session: Session, fresh: list[tuple[int, Submission]], known: set[tuple[str, str]]
) -> dict[int, Outcome]:
    """Insert the batch's rows in a few statements. If that fails for a reason of its records (an
    id committed meanwhile by another writer, a value the database refuses), fall back to one
    savepoint per record: a raced id becomes a replay, a refused record fails alone, and its
    chunk-mates commit as if it were not there. A storage fault fails the chunk (it is raised)."""
    try:
        with session.begin_nested():
            _insert_all(session, [sub for _, sub in fresh], known)
        return {i: Outcome(sub.id, CREATED) for i, sub in fresh}
    except Exception as e:  # noqa: BLE001
        if is_storage_fault(e):
            raise
    outcomes = {}
    for i, sub in fresh:
        try:
            with session.begin_nested():
                _insert_all(session, [sub], known)
            outcomes[i] = Outcome(sub.id, CREATED)
        except IntegrityError as e:
            stored = _stored_hashes(session, [sub.id]).get(sub.id)
            outcomes[i] = (
                _replay(stored, sub) if stored else Outcome(sub.id, INVALID, record_failed(sub, e))
            )
        except Exception as e:  # noqa: BLE001
            if is_storage_fault(e):
                raise
            outcomes[i] = Outcome(sub.id, INVALID, record_failed(sub, e))
    return outcomes


def _insert_all(session: Session, subs: list[Submission], known: set[tuple[str, str]]) -> None:
    """The robot, object and blob rows the records need (unless known), then the records."""
    robots = {("robot", s.parsed.robot_id) for s in subs} - known
    objects = {("object", s.parsed.object_id) for s in subs if s.parsed.object_id} - known
    _insert_ignore(session, Robot.__table__, [{"id": r} for _, r in sorted(robots)])
    _insert_ignore(session, Object.__table__, [{"id": o} for _, o in sorted(objects)])
    blob_rows = {
        p.sha256: dict(
            sha256=p.sha256,
            size=len(p.data),
            content_type=p.inspected.content_type,
            width=p.inspected.width,
            height=p.inspected.height,
        )
        for s in subs
        for p in s.images
    }
    _insert_ignore(session, Blob.__table__, [blob_rows[k] for k in sorted(blob_rows)])
    _insert_records(session, subs)


def _insert_records(session: Session, subs: list[Submission]) -> None:
    rows = [s.row if s.row is not None else _interaction_row(s.parsed, s.digest) for s in subs]
    insert = Interaction.__table__.insert().returning(Interaction.seq, sort_by_parameter_order=True)
    seqs = session.execute(insert, rows).scalars().all()
    links = [
        dict(interaction_seq=seq, position=n, role=p.role, sha256=p.sha256)
        for seq, sub in zip(seqs, subs)
        for n, p in enumerate(sub.images)
    ]
    session.execute(InteractionImage.__table__.insert(), links)
