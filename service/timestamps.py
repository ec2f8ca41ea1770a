"""Times as the service stores and writes them: aware UTC, RFC 3339 with a Z."""

from datetime import datetime, timezone
from typing import Annotated, overload

from pydantic import BeforeValidator, Field


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def utc(dt: datetime) -> datetime:
    """Aware UTC; a naive value (SQLite returns them) is taken as UTC already."""
    return dt.replace(tzinfo=timezone.utc) if dt.tzinfo is None else dt.astimezone(timezone.utc)


@overload
def iso(dt: datetime) -> str: ...
@overload
def iso(dt: None) -> None: ...
def iso(dt: datetime | None) -> str | None:
    """How every answer writes a time: RFC 3339 in UTC with a Z."""
    return utc(dt).isoformat().replace("+00:00", "Z") if dt else None


# A time in an answer's shape: a stored datetime is written by iso(), and documented as one.
Timestamp = Annotated[
    str,
    BeforeValidator(lambda v: iso(v) if isinstance(v, datetime) else v),
    Field(json_schema_extra={"format": "date-time"}, description="ISO 8601, UTC"),
]
