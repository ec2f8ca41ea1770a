"""Interaction records as they arrive: the wire schema, its checks, and what the server derives."""

import hashlib
import json
import math
import warnings
from collections import Counter
from datetime import datetime, timezone
from typing import Annotated, Any, Literal, get_args
from uuid import UUID

import numpy as np
from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StringConstraints,
    ValidationError,
    field_validator,
    model_validator,
)

from curiosity.service.config import get_settings
from curiosity.service.errors import InvalidInput, PayloadTooLarge, invalid

# The record kinds, here once; grasp, push and poke records carry a body object of that name.
Kind = Literal["grasp", "push", "poke", "views"]
KINDS: tuple[str, ...] = get_args(Kind)
BODY_KINDS = ("grasp", "push", "poke")

Name = Annotated[
    str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9._:-]*$")
]


# Physical ranges of every number a record carries (docs/guarantees.md and
# proto/curiosity/v1/ingest.proto say the same). Numbers are JSON numbers: a boolean or a string is
# refused, not converted.
PIXELS_MAX = 65_535  # grasp u, v: pixels, and inside the image (checked against its size)
METRES_MAX = 10.0  # push coordinates and height: metres in the robot frame, within +-10 m
POKE_T_MAX = 1e6  # poke t (time s or depth mm) and reading: within +-1e6
POKE_READING_MAX = 1e6
POKE_T_STEP_MIN = 1e-6  # consecutive poke times at least this far apart
POKE_LINE_MAX = 1e15  # the fitted slope and intercept
CAPTURED_MIN = datetime(
    1970, 1, 1, tzinfo=timezone.utc
)  # captured_at in [1970, 2200), any valid offset
CAPTURED_MAX = datetime(2200, 1, 1, tzinfo=timezone.utc)


# a JSON number within the range
Pixels = Annotated[float, Strict(), Field(ge=0, le=PIXELS_MAX)]
Degrees = Annotated[float, Strict(), Field(ge=0, lt=180)]
Metres = Annotated[float, Strict(), Field(ge=-METRES_MAX, le=METRES_MAX)]
PokeT = Annotated[float, Strict(), Field(ge=-POKE_T_MAX, le=POKE_T_MAX)]
PokeReading = Annotated[float, Strict(), Field(ge=-POKE_READING_MAX, le=POKE_READING_MAX)]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class GraspBody(StrictModel):
    u: Pixels
    v: Pixels
    theta_deg: Degrees
    success: Annotated[bool, Strict()]


class PushBody(StrictModel):
    x_start: Metres
    y_start: Metres
    x_final: Metres
    y_final: Metres
    z_height: Metres


class PokeBody(StrictModel):
    series: list[tuple[PokeT, PokeReading]]


def as_utc(value: datetime, field: str) -> datetime:
    """An aware time in UTC within [CAPTURED_MIN, CAPTURED_MAX); ValueError naming `field` if its
    offset takes it past what a datetime holds, or it is out of that range."""
    try:
        converted = value.astimezone(timezone.utc)
    except OverflowError:
        raise ValueError(
            f"{field}: out of range (between {CAPTURED_MIN:%Y} and {CAPTURED_MAX:%Y})"
        ) from None
    if not CAPTURED_MIN <= converted < CAPTURED_MAX:
        raise ValueError(f"{field}: out of range (between {CAPTURED_MIN:%Y} and {CAPTURED_MAX:%Y})")
    return converted


class RecordIn(StrictModel):
    id: UUID
    kind: Kind
    robot_id: Name
    object_id: Name | None = None
    captured_at: AwareDatetime
    meta: dict[str, Any] = Field(default_factory=dict)
    grasp: GraspBody | None = None
    push: PushBody | None = None
    poke: PokeBody | None = None

    @field_validator("captured_at", mode="before")
    @classmethod
    def _time_text(cls, value):
        if not isinstance(value, (str, datetime)):
            raise ValueError(
                "an RFC 3339 time with a time zone is required (for example 2026-12-12T10:00:00Z)"
            )
        return value

    @field_validator("captured_at")
    @classmethod
    def _time_range(cls, value: datetime) -> datetime:
        as_utc(value, "captured_at")
        return value

    @model_validator(mode="after")
    def _body_matches_kind(self):
        for kind in BODY_KINDS:
            present = getattr(self, kind) is not None
            if kind == self.kind and not present:
                raise ValueError(f"a {self.kind} record needs its '{kind}' object")
            if kind != self.kind and present:
                raise ValueError(f"a {self.kind} record has no '{kind}' object")
        return self


# Image parts each kind takes: role -> (fewest, most); `None` for the most means
# the settings' bound.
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


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    obj = dict(pairs)
    if len(obj) < len(pairs):
        raise _DuplicateKey(
            next(key for key, n in Counter(key for key, _ in pairs).items() if n > 1)
        )
    return obj


def loads_strict(text: str | bytes, field: str = "record") -> Any:
    """JSON without NaN, Infinity or numbers that overflow to infinity (1e400), and without a key
    twice in one object: which value is meant is not guessed (json and orjson keep the last)."""
    try:
        return json.loads(
            text,
            parse_constant=_reject_constant,
            parse_float=_finite_float,
            object_pairs_hook=_unique_keys,
        )
    except _DuplicateKey as e:
        raise InvalidInput(
            f"{field}: the key {str(e.args[0])[:64]!r} appears twice in one JSON object",
            field=field,
        ) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise InvalidInput(f"{field}: not valid JSON ({e})", field=field) from None
    except RecursionError:
        raise InvalidInput(f"{field}: JSON nested too deeply", field=field) from None


def json_depth(value: Any) -> int:
    """How deeply objects and arrays nest in `value` (a scalar: 0), without recursion."""
    depth, level = 0, [(value, 1)]
    while level:
        item, d = level.pop()
        if isinstance(item, dict):
            item = list(item.values())
        if isinstance(item, (list, tuple)):
            depth = max(depth, d)
            level.extend((child, d + 1) for child in item)
    return depth


def parse_record(data: Any) -> RecordIn:
    """Validate a decoded record; InvalidInput naming each bad field (the input is never echoed)."""
    if not isinstance(data, dict):
        raise InvalidInput("record: a JSON object is required", field="record")
    if "kind" in data and data["kind"] not in KINDS:
        raise InvalidInput(
            f"kind: unknown kind {str(data['kind'])[:32]!r} (one of {', '.join(KINDS)})",
            field="kind",
        )
    try:
        record = RecordIn.model_validate(data)
    except ValidationError as e:
        raise invalid(e) from None
    _check_limits(record)
    return record


def _check_limits(record: RecordIn) -> None:
    settings = get_settings()
    depth = json_depth(record.meta)
    if depth > settings.max_meta_depth:
        raise InvalidInput(
            f"meta: nested {depth} deep, over the limit of {settings.max_meta_depth}", field="meta"
        )
    meta_bytes = len(json.dumps(record.meta, separators=(",", ":")))
    if meta_bytes > settings.max_meta_bytes:
        raise PayloadTooLarge(
            f"meta: {meta_bytes} bytes, over the limit of {settings.max_meta_bytes}", field="meta"
        )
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
            raise InvalidInput(
                "poke.series: times (the first of each pair) must increase", field="poke.series"
            )
        if any(b - a < POKE_T_STEP_MIN for a, b in zip(times, times[1:])):
            raise InvalidInput(
                f"poke.series: times must be at least {POKE_T_STEP_MIN:g} apart",
                field="poke.series",
            )
        slope, intercept = fit_poke_line(series)
        if not all(math.isfinite(x) and abs(x) <= POKE_LINE_MAX for x in (slope, intercept)):
            raise InvalidInput(
                f"poke.series: its fitted line is out of range (slope and intercept within "
                f"+-{POKE_LINE_MAX:g})",
                field="poke.series",
            )


def check_grasp_point(record: RecordIn, width: int, height: int) -> None:
    """A grasp's (u, v) is a pixel of its image."""
    g = record.grasp
    if g is not None and not (g.u < width and g.v < height):
        raise InvalidInput(
            f"grasp.u, grasp.v: ({g.u:g}, {g.v:g}) is outside the {width}x{height} image",
            field="grasp",
        )


def check_images(record: RecordIn, roles: list[str]) -> None:
    """The image parts must be exactly those the record's kind takes."""
    expected = IMAGE_ROLES[record.kind]
    for role in roles:
        if role not in expected:
            raise InvalidInput(
                f"{role}: unexpected image part for a {record.kind} record (it takes "
                f"{', '.join(expected)})",
                field=role,
            )
    limit = get_settings().max_images_per_record
    for role, (fewest, most) in expected.items():
        count = roles.count(role)
        most = limit if most is None else most
        if count < fewest:
            raise InvalidInput(
                f"{role}: a {record.kind} record needs {fewest} '{role}' image "
                f"part(s), got {count}",
                field=role,
            )
        if count > most:
            raise InvalidInput(
                f"{role}: at most {most} '{role}' image part(s), got {count}", field=role
            )


def fit_poke_line(series: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares line through (time or depth, reading): the slope and intercept to regress."""
    t, reading = np.asarray(series, dtype=np.float64).T
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        slope, intercept = np.polyfit(t, reading, 1)
    return float(slope), float(intercept)


def content_hash(record: RecordIn, image_hashes: list[tuple[str, str]]) -> str:
    """What a replay must match: the canonical record and its (role, sha256) images in order."""
    body = record.model_dump(mode="json")
    body["captured_at"] = record.captured_at.astimezone(timezone.utc).isoformat()
    canonical = json.dumps(
        {"record": body, "images": image_hashes}, sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(canonical.encode()).hexdigest()
