"""The gRPC form of a record (`curiosity.v1.Record`) as a submission: the same dict the REST record
part holds, checked by the same code. Store processes call `from_wire` on the bytes a stream sent,
so the API process never parses them (and group commit never imports a transport)."""

from datetime import timezone

from google.protobuf.message import DecodeError, Message
from google.protobuf.unknown_fields import UnknownFieldSet

from curiosity.service.errors import InvalidInput, ProblemError
from curiosity.service.interactions.ingest import ImagePart, Submission, record_failed
from curiosity.service.interactions.schema import (
    CAPTURED_MAX,
    CAPTURED_MIN,
    loads_strict,
    parse_record,
)
from curiosity.v1 import ingest_pb2 as pb

MIN_SECONDS, MAX_SECONDS = int(CAPTURED_MIN.timestamp()), int(CAPTURED_MAX.timestamp())


def to_submission(msg: pb.Record) -> Submission:
    """The proto record as the same dict the REST record part holds, checked by the same code."""
    images = [ImagePart(role=img.role, data=img.data) for img in msg.images]
    try:
        kind = msg.WhichOneof("kind")
        if kind is None:
            raise InvalidInput(
                "kind: the record sets none of grasp, push, poke, views", field="kind"
            )
        data = {
            "id": msg.id,
            "kind": kind,
            "robot_id": msg.robot_id,
            "meta": loads_strict(msg.meta_json or "{}", "meta_json"),
        }
        if msg.HasField("object_id"):
            data["object_id"] = msg.object_id
        if msg.HasField("captured_at"):
            ts = msg.captured_at
            if not (MIN_SECONDS <= ts.seconds < MAX_SECONDS and 0 <= ts.nanos < 1_000_000_000):
                raise InvalidInput(
                    "captured_at: out of range (seconds between 1970 and 2200, nanos in [0, 1e9))",
                    field="captured_at",
                )
            data["captured_at"] = ts.ToDatetime(tzinfo=timezone.utc)
        if kind == "grasp":
            g = msg.grasp
            data["grasp"] = {"u": g.u, "v": g.v, "theta_deg": g.theta_deg, "success": g.success}
        elif kind == "push":
            p = msg.push
            data["push"] = {
                k: getattr(p, k) for k in ("x_start", "y_start", "x_final", "y_final", "z_height")
            }
        elif kind == "poke":
            data["poke"] = {"series": [(pt.t, pt.reading) for pt in msg.poke.series]}
        return Submission(record=parse_record(data), images=images)
    except ProblemError as e:
        return Submission(record=None, images=images, error=e)
    except Exception as e:  # noqa: BLE001  (one record's failure is that record's answer)
        sub = Submission(record=None, images=images, claimed_id=msg.id)
        sub.error = record_failed(sub, e)
        return sub


def unknown_field(msg: Message, path: str = "record") -> tuple[str, int] | None:
    """Where `msg` or a message in it holds a field its schema does not (the parser keeps those
    aside, unread), and that field's number: ("record.grasp", 9); None if nowhere."""
    fields = UnknownFieldSet(msg)
    if len(fields):
        return path, fields[0].field_number
    for descriptor, value in msg.ListFields():
        if descriptor.message_type is not None:
            items = value if descriptor.is_repeated else [value]
            for i, item in enumerate(items):
                where = f"{path}.{descriptor.name}" + (f"[{i}]" if descriptor.is_repeated else "")
                if found := unknown_field(item, where):
                    return found
    return None


def from_wire(raw: bytes) -> Submission:
    try:
        msg = pb.Record.FromString(raw)
    except DecodeError:
        return Submission(
            record=None,
            error=InvalidInput("record: not a curiosity.v1.Record message", field="record"),
        )
    size = msg.ByteSize()
    msg.DiscardUnknownFields()
    if msg.ByteSize() != size:  # it held fields not in curiosity.v1: refused, as REST refuses them
        found = unknown_field(pb.Record.FromString(raw))
        assert found is not None, "what DiscardUnknownFields dropped is an unknown field"
        where, number = found
        return Submission(
            record=None,
            claimed_id=msg.id,
            error=InvalidInput(
                f"{where}: field {number} is not in curiosity.v1 (or not of the type it has there)",
                field=where,
            ),
        )
    submission = to_submission(msg)
    submission.claimed_id = msg.id
    return submission
