"""Orphan blobs: written before a record whose transaction never committed (a crash, a conflict
lost in a race), or left by a deleted record. Content addressing makes them harmless; the sweep
reclaims their space, and never a blob that a record committed beside it names.

Why a lock. Ingest writes a record's images (a blob already there is left as it is) and then
commits the record; the sweep decides that a blob is unreferenced and then deletes it. Unordered,
the two lose an acknowledged image: the write finds the blob present, the sweep deletes it, the
record commits naming it. Checking first and deleting later cannot be made safe by any pause or
second look, on a folder or on S3 (a HEAD then a DELETE), so the two serialize on a lock per
bucket of keys (the first byte of the hash, 256 buckets), held to the end of a transaction:
- the sweep takes a bucket's lock exclusively, then reads what refers to that bucket's
  candidates, deletes the unreferenced ones' rows and blobs, and commits;
- ingest holds its images' buckets shared from before it inserts their links to its commit, and
  from the time it holds them on, each blob it links has been found stored or written again.
Whichever comes second sees what the first did: a sweep after the commit reads the new links and
keeps the blobs; a record after the sweep finds its blobs gone and writes them again before its
commit. On PostgreSQL the lock is a transaction-scoped advisory lock, which ingest takes before it
writes the blobs (the write finds what is there); the sweep's reference check is a statement of
its own after its lock is granted, so READ COMMITTED shows it every commit before. On SQLite it is
the database's write lock, which every write transaction takes at its start (BEGIN IMMEDIATE,
`curiosity.service.storage.db`) and ingest takes after the writes, so that store processes write
blobs side by side; under it ingest checks that each blob is still stored (a stat) and writes again
any that a sweep removed since. Ingest takes its shared locks in ascending order and the sweep holds
one bucket at a time, so they cannot deadlock. Blobs that no record names (model
files, checkpoints, gallery blobs) are written under new keys and referred to within seconds; the
grace period keeps them."""

import logging
from collections.abc import Callable, Iterable
from itertools import groupby

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import (
    Blob,
    GalleryAddition,
    InteractionImage,
    Job,
    TrainedModel,
)

log = logging.getLogger("curiosity.sweep")

# "blob": the first key of the two-key advisory locks (apart from one-key ones)
LOCK_SPACE = 0x626C6F62
CHUNK = 500  # keys deleted in one transaction


def bucket(key: str) -> int:
    return int(key[:2], 16)


def hold_blobs(session: Session, keys: Iterable[str], *, exclusive: bool = False) -> None:
    """Hold the lock of the buckets of `keys` until the session's transaction ends: shared to
    write and link blobs, exclusive to delete them. On SQLite a write
    transaction holds it already."""
    if session.get_bind().dialect.name != "postgresql":
        return
    buckets = sorted({bucket(k) for k in keys})
    if buckets:
        lock = "pg_advisory_xact_lock" if exclusive else "pg_advisory_xact_lock_shared"
        session.execute(
            text(f"SELECT {lock}(:space, b) FROM unnest(CAST(:buckets AS int[])) AS b"),
            {"space": LOCK_SPACE, "buckets": buckets},
        )


def referenced(session: Session, keys: list[str] | None = None) -> set[str]:
    """The blob keys that an image link, job checkpoint or result (an export's files), model
    (checkpoint, artifacts, retrieval index) or gallery addition refers to: all of them, or those
    among `keys`."""

    def among(column):
        query = select(column).where(column.is_not(None))
        return query if keys is None else query.where(column.in_(keys))

    found = set(session.scalars(among(InteractionImage.sha256).distinct()))
    found |= set(session.scalars(among(Job.checkpoint)))
    for (result,) in session.execute(
        select(Job.result).where(Job.result.is_not(None))
    ):  # an export's files
        found |= {f["sha256"] for f in (result or {}).get("files", [])}
    for column in (
        GalleryAddition.vectors,
        GalleryAddition.rows,
    ):  # what API processes added to a gallery since
        found |= set(session.scalars(among(column)))
    for checkpoint, artifacts, gallery in session.execute(
        select(TrainedModel.checkpoint, TrainedModel.artifacts, TrainedModel.gallery)
    ):
        found |= {checkpoint, *(artifacts or {}).values()}
        if gallery:  # the retrieval index and its rows (curiosity.service.serving.gallery)
            found |= {gallery.get("index"), gallery.get("rows")}
    found.discard(None)
    return found if keys is None else found & set(keys)


UNFINISHED_AGE_S = 600.0  # no write of a blob, a 56 MB checkpoint included, takes this long


def sweep_orphans(
    session: Session,
    blobs: BlobStore,
    *,
    grace_s: float = 3600,
    dry_run: bool = False,
    before_delete: Callable[[list[str]], None] | None = None,
) -> list[str]:
    """Remove blobs older than `grace_s` that nothing refers to, with their rows, and what writes
    cut short left as long ago; the keys removed (with `dry_run`, those it would remove).
    `session` is of `Database.session()`; each bucket's chunk is a transaction of its own.
    `before_delete(keys)` runs after a chunk's reference check, the lock held (for tests: a write
    landing there)."""
    known = referenced(session)
    session.rollback()  # a cheap first pass, without holding anything while the store is listed
    candidates = sorted(key for key in blobs.keys(older_than_s=grace_s) if key not in known)
    if dry_run:
        return candidates
    # writes a crash cut short (never under a key): at least UNFINISHED_AGE_S old, whatever the
    # grace, since a younger temporary file may be a write in progress
    age = max(grace_s, UNFINISHED_AGE_S)
    if unfinished := blobs.remove_unfinished(age):
        log.info("removed %d unfinished write(s) older than %g s", unfinished, age)
    removed = []
    for _, group in groupby(candidates, key=bucket):
        keys = list(group)
        for start in range(0, len(keys), CHUNK):
            removed += _remove(session, blobs, keys[start : start + CHUNK], before_delete)
    return removed


def _remove(session: Session, blobs: BlobStore, keys: list[str], before_delete) -> list[str]:
    """One transaction: lock the keys' bucket, keep what is referenced now, delete the rest."""
    try:
        hold_blobs(session, keys, exclusive=True)
        kept = referenced(session, keys)
        doomed = [key for key in keys if key not in kept]
        if before_delete is not None:
            before_delete(doomed)
        if doomed:
            session.execute(Blob.__table__.delete().where(Blob.sha256.in_(doomed)))
            blobs.delete_many(doomed)  # before the commit: the lock must cover it
        session.commit()
        return doomed
    except BaseException:
        session.rollback()
        raise
