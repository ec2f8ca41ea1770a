"""Interaction records as they arrive: the wire schema, its checks, and what the server derives."""

import hashlib
import json
import math
from datetime import timezone
from typing import Annotated, Any, Literal
from uuid import UUID

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, StringConstraints, ValidationError, model_validator

from service.config import get_settings
from service.errors import InvalidInput, PayloadTooLarge, invalid

# The record kinds, here once; grasp, push and poke records carry a body object of that name.
KINDS = ("grasp", "push", "poke", "views")
BODY_KINDS = ("grasp", "push", "poke")

Name = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9._:-]*$")]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class GraspBody(Strict):
    u: float = Field(ge=0)
    v: float = Field(ge=0)
    theta_deg: float = Field(ge=0, lt=180)
    success: bool


class PushBody(Strict):
    x_start: float
    y_start: float
    x_final: float
    y_final: float
    z_height: float


class PokeBody(Strict):
    series: list[tuple[float, float]]


class RecordIn(Strict):
    id: UUID
    kind: Literal[KINDS]
    robot_id: Name
    object_id: Name | None = None
    captured_at: AwareDatetime
    meta: dict[str, Any] = Field(default_factory=dict)
    grasp: GraspBody | None = None
    push: PushBody | None = None
    poke: PokeBody | None = None

    @model_validator(mode="after")
    def _body_matches_kind(self):
        for kind in BODY_KINDS:
            present = getattr(self, kind) is not None
            if kind == self.kind and not present:
                raise ValueError(f"a {self.kind} record needs its '{kind}' object")
            if kind != self.kind and present:
                raise ValueError(f"a {self.kind} record has no '{kind}' object")
        return self


# Image parts each kind takes: role -> (fewest, most); `None` for the most means the settings' bound.
IMAGE_ROLES: dict[str, dict[str, tuple[int, int | None]]] = {
    "grasp": {"image": (1, 1)},
    "poke": {"image": (1, 1)},
    "push": {"image_before": (1, 1), "image_after": (1, 1)},
    "views": {"view": (2, None)},
}


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a finite number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is not a finite number")
    return value


def loads_strict(text: str | bytes, field: str = "record") -> Any:
    """JSON without NaN, Infinity or numbers that overflow to infinity (1e400)."""
    try:
        return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except (ValueError, UnicodeDecodeError) as e:
        raise InvalidInput(f"{field}: not valid JSON ({e})", field=field) from None


def parse_record(data: Any) -> RecordIn:
    """Validate a decoded record; InvalidInput naming each bad field (the input is never echoed)."""
    if not isinstance(data, dict):
        raise InvalidInput("record: a JSON object is required", field="record")
    if "kind" in data and data["kind"] not in KINDS:
        raise InvalidInput(f"kind: unknown kind {str(data['kind'])[:32]!r} (one of {', '.join(KINDS)})", field="kind")
    try:
        record = RecordIn.model_validate(data)
    except ValidationError as e:
        raise invalid(e) from None
    _check_limits(record)
    return record


def _check_limits(record: RecordIn) -> None:
    settings = get_settings()
    meta_bytes = len(json.dumps(record.meta, separators=(",", ":")))
    if meta_bytes > settings.max_meta_bytes:
        raise PayloadTooLarge(f"meta: {meta_bytes} bytes, over the limit of {settings.max_meta_bytes}", field="meta")
    if record.poke is not None:
        series = record.poke.series
        if not settings.min_poke_points <= len(series) <= settings.max_poke_points:
            raise InvalidInput(
                f"poke.series: {len(series)} points; between {settings.min_poke_points} and "
                f"{settings.max_poke_points} are required",
                field="poke.series",
            )
        times = [t for t, _ in series]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise InvalidInput("poke.series: times (the first of each pair) must increase", field="poke.series")


def check_images(record: RecordIn, roles: list[str]) -> None:
    """The image parts must be exactly those the record's kind takes."""
    expected = IMAGE_ROLES[record.kind]
    for role in roles:
        if role not in expected:
            raise InvalidInput(
                f"{role}: unexpected image part for a {record.kind} record (it takes {', '.join(expected)})",
                field=role,
            )
    limit = get_settings().max_images_per_record
    for role, (fewest, most) in expected.items():
        count = roles.count(role)
        most = limit if most is None else most
        if count < fewest:
            raise InvalidInput(f"{role}: a {record.kind} record needs {fewest} '{role}' image part(s), got {count}", field=role)
        if count > most:
            raise InvalidInput(f"{role}: at most {most} '{role}' image part(s), got {count}", field=role)


def fit_poke_line(series: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares line through (time or depth, reading): the slope and intercept to regress."""
    t, reading = np.asarray(series, dtype=np.float64).T
    slope, intercept = np.polyfit(t, reading, 1)
    return float(slope), float(intercept)


def content_hash(record: RecordIn, image_hashes: list[tuple[str, str]]) -> str:
    """What a replay must match: the canonical record and its (role, sha256) images in order."""
    body = record.model_dump(mode="json")
    body["captured_at"] = record.captured_at.astimezone(timezone.utc).isoformat()
    canonical = json.dumps({"record": body, "images": image_hashes}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()
