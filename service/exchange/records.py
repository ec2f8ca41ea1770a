"""What an export holds: the stored records a selection names, in one canonical order (by record
id, kind by kind), each as an `Item`, the record's wire form (what a robot sent: the import sends
it again) with the figures the server derived and the images' bytes.

The order is a function of the set of records, so a job's snapshot exports to the same bytes every
time. Records are read a page at a time, by keyset on the id, in one read transaction (what was
committed when the export began, however long it runs)."""

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone

from sqlalchemy import select
from sqlalchemy.orm import Session

from curiosity.service.errors import InvalidInput, NotFound
from curiosity.service.interactions.schema import KINDS
from curiosity.service.interactions.splits import SPLITS, split_of
from curiosity.service.interactions.stored import Unreadable, read_bytes, skip_note
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import Blob, Interaction, Job, JobRecord

PAGE = 200  # records a query reads at once (their images are read one record at a time)
EXTENSIONS = {"image/png": "png", "image/jpeg": "jpg"}

# the body fields of each kind as the wire carries them, and what the server derives from them
BODY = {
    "grasp": ("u", "v", "theta_deg", "success"),
    "push": ("x_start", "y_start", "x_final", "y_final", "z_height"),
    "poke": ("series",),
    "views": (),
}
DERIVED = {
    "grasp": ("angle_bin",),
    "poke": ("poke_slope", "poke_intercept"),
    "push": (),
    "views": (),
}


@dataclass(frozen=True)
class Selection:
    """Which stored records an export holds. None: any. A snapshot is a training job's dataset as
    it fixed it (docs/design.md, "Reproducibility"); without one, every record not quarantined."""

    kinds: tuple[str, ...] = KINDS
    robot: str | None = None
    since: datetime | None = None  # captured at or after
    split: str | None = None
    snapshot: str | None = None  # a job id

    def __post_init__(self):
        for kind in self.kinds:
            if kind not in KINDS:
                raise InvalidInput(
                    f"kind: unknown kind {kind!r} (one of {', '.join(KINDS)})", field="kind"
                )
        if self.split is not None and self.split not in SPLITS:
            raise InvalidInput(
                f"split: unknown split {self.split!r} (one of {', '.join(SPLITS)})", field="split"
            )
        if self.since is not None and self.since.tzinfo is None:
            raise InvalidInput(
                "since: give a time with its offset (e.g. 2026-01-01T00:00:00Z)", field="since"
            )

    def to_dict(self) -> dict:
        return {
            "kinds": list(self.kinds),
            "robot": self.robot,
            "split": self.split,
            "snapshot": self.snapshot,
            "since": self.since.isoformat() if self.since else None,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Selection":
        since = data.get("since")
        return cls(
            kinds=tuple(data.get("kinds") or KINDS),
            robot=data.get("robot"),
            split=data.get("split"),
            snapshot=data.get("snapshot"),
            since=datetime.fromisoformat(since) if since else None,
        )


@dataclass
class Image:
    role: str
    sha256: str
    content_type: str
    data: bytes

    @property
    def extension(self) -> str:
        return EXTENSIONS.get(self.content_type, "bin")


@dataclass
class Item:
    """One exported record: `wire` is its REST JSON (id, kind, robot_id, object_id, captured_at,
    meta and the kind's body), `derived` what the server computed, `split` where it belongs."""

    wire: dict
    derived: dict
    split: str
    images: list[Image] = field(default_factory=list)

    @property
    def id(self) -> str:
        return self.wire["id"]

    @property
    def kind(self) -> str:
        return self.wire["kind"]

    @property
    def size(self) -> int:
        return sum(len(im.data) for im in self.images) + 512


def captured_iso(when: datetime) -> str:
    """The wire's time: UTC with a Z, to the microsecond (what the database stores)."""
    when = (
        when.replace(tzinfo=timezone.utc) if when.tzinfo is None else when.astimezone(timezone.utc)
    )
    return when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def wire_of(row: Interaction) -> dict:
    body = (
        {"series": row.poke_series}
        if row.kind == "poke"
        else {f: getattr(row, f) for f in BODY[row.kind]}
    )
    wire = {
        "id": row.id,
        "kind": row.kind,
        "robot_id": row.robot_id,
        "object_id": row.object_id,
        "captured_at": captured_iso(row.captured_at),
        "meta": row.meta or {},
    }
    if row.kind != "views":
        wire[row.kind] = body
    return wire


def query_of(sel: Selection, kind: str):
    query = select(Interaction).where(Interaction.kind == kind)
    if sel.snapshot is not None:
        query = query.join(JobRecord, JobRecord.interaction_seq == Interaction.seq).where(
            JobRecord.job_id == sel.snapshot
        )
    else:
        query = query.where(Interaction.quarantined_at.is_(None))
    if sel.robot is not None:
        query = query.where(Interaction.robot_id == sel.robot)
    if sel.since is not None:
        query = query.where(Interaction.captured_at >= sel.since)
    return query.order_by(Interaction.id)


def check_snapshot(session: Session, sel: Selection) -> None:
    """404 naming the job when the selection's snapshot is not a job that has fixed its dataset."""
    if sel.snapshot is None:
        return
    job = session.get(Job, sel.snapshot)
    if job is None or not job.snapshot:
        raise NotFound(
            f"snapshot: no job with id {sel.snapshot} has fixed a dataset", field="snapshot"
        )


def items(
    session: Session, blobs: BlobStore, sel: Selection, kind: str, skipped: list[dict]
) -> Iterator[Item]:
    """The selection's records of `kind`, by id, with their images; a record whose image is missing
    or unreadable is left out and named in `skipped`."""
    query, after = query_of(sel, kind), ""
    while True:
        rows = list(session.scalars(query.where(Interaction.id > after).limit(PAGE)))
        if not rows:
            return
        after = rows[-1].id
        types = dict(
            session.execute(
                select(Blob.sha256, Blob.content_type).where(
                    Blob.sha256.in_({link.sha256 for row in rows for link in row.images})
                )
            ).all()
        )
        for row in rows:
            split = split_of(row.meta, row.object_id)
            if sel.split is not None and split != sel.split:
                continue
            try:
                images = [
                    Image(
                        link.role,
                        link.sha256,
                        types.get(link.sha256, ""),
                        read_bytes(blobs, link.sha256),
                    )
                    for link in row.images
                ]
            except Unreadable as e:
                skipped.append(skip_note(row.id, row.kind, e))
                continue
            yield Item(wire_of(row), {f: getattr(row, f) for f in DERIVED[kind]}, split, images)
        session.expunge_all()  # a page's rows are not kept


class Fingerprint:
    """Names the set of records exported (their ids and content hashes, in export order)."""

    def __init__(self):
        self._h = hashlib.sha256()
        self.count = 0

    def add(self, item: Item) -> None:
        self._h.update(json.dumps(item.wire, sort_keys=True, separators=(",", ":")).encode())
        for im in item.images:
            self._h.update(im.sha256.encode())
        self.count += 1

    def hexdigest(self) -> str:
        return self._h.hexdigest()
