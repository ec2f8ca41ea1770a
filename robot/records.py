"""Interaction records as a robot builds them, and their two wire forms (REST JSON, gRPC message).

The shapes follow docs/design.md "Interaction records": a record JSON with `id`, `kind`, `robot_id`,
`object_id`, `captured_at`, `meta` and the kind's body, plus images named by role. The client checks
what it can before a record is spooled, so a record the server would reject
never waits in the spool.
"""

from __future__ import annotations

import json
import math
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from google.protobuf.timestamp_pb2 import Timestamp

import curiosity.v1.ingest_pb2 as pb

KINDS = ("grasp", "push", "poke", "views")

# role -> (fewest, most) image parts per kind; None = no client-side bound
IMAGE_ROLES: dict[str, dict[str, tuple[int, int | None]]] = {
    "grasp": {"image": (1, 1)},
    "poke": {"image": (1, 1)},
    "push": {"image_before": (1, 1), "image_after": (1, 1)},
    "views": {"view": (2, None)},
}

# Ids of records built from a (namespace, key) pair: the same key always gives the same id, so a
# robot that re-collects after a restart re-sends the same record (a duplicate), never a new one.
ID_NAMESPACE = uuid.UUID("6a1f3c52-94b1-4c2e-9a57-3d0f1c8e2b71")


def stable_id(*parts: object) -> str:
    return str(uuid.uuid5(ID_NAMESPACE, "/".join(str(p) for p in parts)))


def iso_z(when: datetime) -> str:
    """ISO 8601 in UTC with a `Z`, millisecond precision (what the proto Timestamp round-trips)."""
    if when.tzinfo is None:
        raise ValueError("captured_at must be timezone-aware")
    when = when.astimezone(timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%S.") + f"{when.microsecond // 1000:03d}Z"


def parse_iso(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


class RecordError(ValueError):
    """A record that cannot be valid; the message names the field."""


@dataclass(frozen=True)
class Image:
    role: str
    data: bytes


@dataclass(frozen=True)
class Grasp:
    u: float
    v: float
    theta_deg: float  # [0, 180)
    success: bool

    def body(self) -> dict:
        return {"u": self.u, "v": self.v, "theta_deg": self.theta_deg, "success": self.success}


@dataclass(frozen=True)
class Push:  # metres, robot frame
    x_start: float
    y_start: float
    x_final: float
    y_final: float
    z_height: float

    def body(self) -> dict:
        return {
            "x_start": self.x_start,
            "y_start": self.y_start,
            "x_final": self.x_final,
            "y_final": self.y_final,
            "z_height": self.z_height,
        }


@dataclass(frozen=True)
class Poke:
    series: tuple[tuple[float, float], ...]  # (time or depth, reading), first element increasing

    def body(self) -> dict:
        return {"series": [[t, r] for t, r in self.series]}


_BODY_TYPES = {"grasp": Grasp, "push": Push, "poke": Poke}


@dataclass
class Record:
    """One interaction. `body` is a Grasp, Push or Poke, or None for views."""

    kind: str
    robot_id: str
    images: list[Image]
    body: Grasp | Push | Poke | None = None
    object_id: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    captured_at: datetime = field(default_factory=lambda: datetime.now(timezone.utc))
    id: str = field(default_factory=lambda: str(uuid.uuid4()))

    # -- checks ------------------------------------------------------------------------------------
    def validate(self) -> Record:
        if self.kind not in KINDS:
            raise RecordError(f"kind: unknown kind {self.kind!r}")
        try:
            uuid.UUID(self.id)
        except ValueError:
            raise RecordError("id: not a UUID") from None
        want = _BODY_TYPES.get(self.kind)
        if want is None and self.body is not None:
            raise RecordError(f"{self.kind}: a views record has no body")
        if want is not None and not isinstance(self.body, want):
            raise RecordError(f"{self.kind}: a {self.kind} record needs a {want.__name__} body")
        if isinstance(self.body, Grasp):
            if not 0 <= self.body.theta_deg < 180:
                raise RecordError("grasp.theta_deg: must be in [0, 180)")
            if self.body.u < 0 or self.body.v < 0:
                raise RecordError("grasp.u: pixel coordinates are not negative")
        if isinstance(self.body, Poke):
            ts = [t for t, _ in self.body.series]
            if len(ts) < 3:
                raise RecordError("poke.series: at least 3 points")
            if any(b <= a for a, b in zip(ts, ts[1:])):
                raise RecordError("poke.series: times must increase")
        for name, value in _numbers(self.body.body() if self.body else {}):
            if not math.isfinite(value):
                raise RecordError(f"{self.kind}.{name}: not a finite number")
        roles = [im.role for im in self.images]
        expected = IMAGE_ROLES[self.kind]
        for role in roles:
            if role not in expected:
                raise RecordError(f"{role}: not an image role of a {self.kind} record")
        for role, (fewest, most) in expected.items():
            n = roles.count(role)
            if n < fewest or (most is not None and n > most):
                raise RecordError(f"{role}: {n} image part(s) for a {self.kind} record")
        json.dumps(self.meta, allow_nan=False)  # raises on NaN or non-JSON values
        return self

    # -- REST form ---------------------------------------------------------------------------------
    def to_json(self) -> dict:
        out = {
            "id": self.id,
            "kind": self.kind,
            "robot_id": self.robot_id,
            "object_id": self.object_id,
            "captured_at": iso_z(self.captured_at),
            "meta": self.meta,
        }
        if self.body is not None:
            out[self.kind] = self.body.body()
        return out

    def json_bytes(self) -> bytes:
        return json.dumps(self.to_json(), separators=(",", ":"), allow_nan=False).encode()

    @classmethod
    def from_json(cls, data: dict, images: list[tuple[str, bytes]]) -> Record:
        kind = data["kind"]
        body = None
        if kind in ("grasp", "push"):
            body = _BODY_TYPES[kind](**data[kind])
        elif kind == "poke":
            body = Poke(tuple((float(t), float(r)) for t, r in data["poke"]["series"]))
        return cls(
            kind=kind,
            robot_id=data["robot_id"],
            images=[Image(r, b) for r, b in images],
            body=body,
            object_id=data.get("object_id"),
            meta=data.get("meta") or {},
            captured_at=parse_iso(data["captured_at"]),
            id=data["id"],
        )

    # -- gRPC form ---------------------------------------------------------------------------------
    def to_proto(self) -> pb.Record:
        ts = Timestamp()
        ts.FromDatetime(self.captured_at.astimezone(timezone.utc).replace(tzinfo=None))
        msg = pb.Record(
            id=self.id,
            robot_id=self.robot_id,
            captured_at=ts,
            meta_json=json.dumps(self.meta, separators=(",", ":"), allow_nan=False)
            if self.meta
            else "",
            images=[pb.Image(role=im.role, data=im.data) for im in self.images],
        )
        if self.object_id is not None:
            msg.object_id = self.object_id
        if isinstance(self.body, Grasp):
            msg.grasp.CopyFrom(pb.Grasp(**self.body.body()))
        elif isinstance(self.body, Push):
            msg.push.CopyFrom(pb.Push(**self.body.body()))
        elif isinstance(self.body, Poke):
            msg.poke.CopyFrom(
                pb.Poke(series=[pb.PokePoint(t=t, reading=r) for t, r in self.body.series])
            )
        else:
            msg.views.CopyFrom(pb.Views())
        return msg


def _numbers(body: dict, prefix: str = ""):
    for key, value in body.items():
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)):
            yield prefix + key, float(value)
        elif isinstance(value, list):
            for row in value:
                for x in row:
                    yield prefix + key, float(x)
