"""Reading stored interactions: listing with filters and a cursor, one record whole, counts."""

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import extract, func, select
from sqlalchemy.orm import Session

from curiosity.service.errors import InvalidInput, NotFound
from curiosity.service.interactions.schema import KINDS, as_utc
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import Blob, Interaction
from curiosity.service.timestamps import iso, utcnow

SEQ_MAX = 2**63 - 1  # the largest seq (and cursor) the database stores


def to_dict(row: Interaction, with_images: bool = True) -> dict:
    out: dict[str, Any] = {
        "id": row.id,
        "kind": row.kind,
        "robot_id": row.robot_id,
        "object_id": row.object_id,
        "captured_at": iso(row.captured_at),
        "received_at": iso(row.received_at),
        "meta": row.meta,
    }
    if row.quarantined_at is not None:
        out["quarantined_at"] = iso(row.quarantined_at)
    if row.kind == "grasp":
        out["grasp"] = {
            "u": row.u,
            "v": row.v,
            "theta_deg": row.theta_deg,
            "success": row.success,
            "angle_bin": row.angle_bin,
        }
    elif row.kind == "push":
        out["push"] = {
            k: getattr(row, k) for k in ("x_start", "y_start", "x_final", "y_final", "z_height")
        }
    elif row.kind == "poke":
        out["poke"] = {
            "series": row.poke_series,
            "slope": row.poke_slope,
            "intercept": row.poke_intercept,
        }
    if with_images:
        out["images"] = [
            {
                "role": link.role,
                "sha256": link.sha256,
                "width": link.blob.width,
                "height": link.blob.height,
                "content_type": link.blob.content_type,
            }
            for link in row.images
        ]
    return out


def _as_utc(dt: datetime | None, field: str) -> datetime | None:
    if dt is None:
        return None
    if dt.tzinfo is None:
        raise InvalidInput(
            f"{field}: a time filter needs a time zone (for example 2026-12-12T10:00:00Z)",
            field=field,
        )
    try:
        return as_utc(dt, field)
    except ValueError as e:
        raise InvalidInput(str(e), field=field) from None


def list_interactions(
    session: Session,
    *,
    kind: str | None = None,
    robot_id: str | None = None,
    object_id: str | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
    cursor: str | None = None,
    limit: int = 100,
) -> dict:
    """A page of records in arrival order; `next_cursor` fetches the next page (None at the end)."""
    if kind is not None and kind not in KINDS:
        raise InvalidInput(f"kind: unknown kind {kind!r} (one of {', '.join(KINDS)})", field="kind")
    query = select(Interaction).order_by(Interaction.seq).limit(limit + 1)
    if cursor:
        if not (
            cursor.isascii() and cursor.isdigit() and len(cursor) <= 19 and int(cursor) <= SEQ_MAX
        ):
            raise InvalidInput("cursor: not a cursor this server gave", field="cursor")
        after = int(cursor)
        query = query.where(Interaction.seq > after)
    for column, value in (
        (Interaction.kind, kind),
        (Interaction.robot_id, robot_id),
        (Interaction.object_id, object_id),
    ):
        if value is not None:
            query = query.where(column == value)
    if (since := _as_utc(since, "since")) is not None:
        query = query.where(Interaction.captured_at >= since)
    if (until := _as_utc(until, "until")) is not None:
        query = query.where(Interaction.captured_at < until)
    rows = session.scalars(query).all()
    page = rows[:limit]
    return {
        "items": [to_dict(r) for r in page],
        "next_cursor": str(page[-1].seq) if len(rows) > limit else None,
    }


def get_interaction(session: Session, interaction_id: str) -> dict:
    row = session.scalar(select(Interaction).where(Interaction.id == interaction_id))
    if row is None:
        raise NotFound(f"no interaction with id {interaction_id}", field="id")
    return to_dict(row)


def stats(session: Session, top: int = 50, days: int = 30) -> dict:
    """Records per kind, and per robot and per object for the `top` of each with the most records
    (ties by id), with how many there are in all: a fleet's objects can be thousands. Per day of
    arrival (UTC) and kind over the last `days` days: when records came, whatever the robots'
    clocks said (a simulator's captured_at is one fixed day)."""

    def grouped(column, limit: int | None = None):
        query = select(column, func.count().label("n")).where(column.is_not(None)).group_by(column)
        if limit is not None:
            query = query.order_by(func.count().desc(), column).limit(limit)
        return dict(session.execute(query).all())

    def distinct(column) -> int:
        return session.execute(select(func.count(func.distinct(column)))).scalar_one()

    counts = {kind: 0 for kind in KINDS} | grouped(Interaction.kind)
    year, month, dom = day = [
        extract(part, Interaction.received_at) for part in ("year", "month", "day")
    ]
    since = utcnow() - timedelta(days=days)
    per_day: dict[str, dict[str, int]] = {}
    for y, m, d, kind, n in session.execute(
        select(year, month, dom, Interaction.kind, func.count())
        .where(Interaction.received_at >= since)
        .group_by(*day, Interaction.kind)
    ):
        per_day.setdefault(f"{int(y):04d}-{int(m):02d}-{int(d):02d}", {})[kind] = n
    return {
        "counts": counts,
        "total": sum(counts.values()),
        "robots": grouped(Interaction.robot_id, top),
        "robots_total": distinct(Interaction.robot_id),
        "objects": grouped(Interaction.object_id, top),
        "objects_total": distinct(Interaction.object_id),
        "blobs": session.scalar(select(func.count()).select_from(Blob)),
        "received_per_day": dict(sorted(per_day.items())),
    }


def read_blob(session: Session, blobs: BlobStore, sha256: str) -> tuple[bytes, str]:
    row = session.get(Blob, sha256.lower())
    if row is None:
        raise NotFound(f"no blob with sha256 {sha256}", field="sha256")
    return blobs.get(row.sha256), row.content_type
