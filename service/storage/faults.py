"""Storage faults by name: a full disk (507, gRPC RESOURCE_EXHAUSTED) and any other failure of the
database or the blob store (503, gRPC UNAVAILABLE). Answers never carry the exception's text or a
path: those go to the log."""

import errno
import logging
from collections.abc import Iterator

from curiosity.service.errors import (
    BlobCorrupt,
    BlobMissing,
    InsufficientStorage,
    ProblemError,
    Unavailable,
)
from curiosity.service.storage.blobs import CorruptBlob, MissingBlob

log = logging.getLogger("curiosity.storage")

FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
PG_DISK_FULL = "53100"  # insufficient_resources / disk_full


def _chain(exc: BaseException | None) -> Iterator[BaseException]:
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = getattr(exc, "orig", None) or exc.__cause__ or exc.__context__


def is_full(exc: BaseException) -> bool:
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in FULL_ERRNOS:
            return True
        if getattr(e, "sqlstate", None) == PG_DISK_FULL:
            return True
        if type(e).__name__ == "OperationalError" and "disk is full" in str(e):  # SQLITE_FULL
            return True
    return False


def is_storage_fault(exc: BaseException) -> bool:
    """The database or blob store failed (not the input): connection lost, locked, read-only,
    permission denied, the S3 endpoint down."""
    from sqlalchemy.exc import DataError, DBAPIError, IntegrityError

    for e in _chain(exc):
        if isinstance(e, (IntegrityError, DataError)):
            return False
        if isinstance(e, (OSError, DBAPIError)) or type(e).__module__.startswith(
            ("botocore", "boto3")
        ):
            return True
        if type(e).__name__ == "OperationalError":  # sqlite3 / psycopg, unwrapped
            return True
    return False


def _storage_errors() -> tuple[type[BaseException], ...]:
    from botocore.exceptions import BotoCoreError, ClientError
    from sqlalchemy.exc import DBAPIError

    return OSError, DBAPIError, BotoCoreError, ClientError, CorruptBlob, MissingBlob


# the exception classes a storage fault or a blob gone or wrong comes as (and others too)
STORAGE_ERRORS = _storage_errors()


def _blob_problem(exc: CorruptBlob | MissingBlob) -> ProblemError:
    """A blob that is gone or wrong is no outage: it stays so until its bytes are sent again."""
    if isinstance(exc, CorruptBlob):
        return BlobCorrupt(
            f"blob corrupt: the bytes stored as {exc.key} do not have that sha256, so they are "
            "not served; storing the same bytes again (a robot resending the image) repairs it",
            field="sha256",
        )
    return BlobMissing(
        f"blob missing: {exc.key} was stored but its bytes are gone from the blob store; "
        "storing the same bytes again (a robot resending the image) restores it",
        field="sha256",
    )


def storage_problem(exc: BaseException, what: str | None = None) -> ProblemError | None:
    """The named 507/503 for a storage fault (logged with its cause), the 404/500 of a blob missing
    or corrupt; None if `exc` is none of these. `what`: what was not stored ("the
    record"), for a write."""
    if isinstance(exc, ProblemError):
        return exc
    if isinstance(
        exc, (CorruptBlob, MissingBlob)
    ):  # before the fault checks: it may carry an S3 error
        return _blob_problem(exc)
    then = f"{what} was not stored; send it again later" if what else "try again later"
    if is_full(exc):
        log.error("storage is full: %s: %s", type(exc).__name__, exc)
        return InsufficientStorage(f"storage is full: {then}")
    if is_storage_fault(exc):
        log.error("storage failed: %s: %s", type(exc).__name__, exc)
        return Unavailable(f"storage is unavailable: {then}")
    return None
