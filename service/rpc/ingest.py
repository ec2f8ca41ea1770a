"""IngestService: a bidirectional stream of records in and one ack per record out, in order.

The API process does not parse the records: it hands the bytes to the store processes
(service.store_pool), which check and store them in chunks shared with every other stream and
REST request. An ack is sent only once its record is
committed; a client that reconnects resends what was not acked and gets `duplicate` for any
record that was committed before its ack was lost."""

import asyncio
from datetime import timezone

import grpc

from google.protobuf.message import DecodeError

from curiosity.v1 import ingest_pb2 as pb
from service import ingest
from service.errors import InvalidInput, ProblemError, Unavailable
from service.ingest import ImagePart, Submission
from service.records import loads_strict, parse_record
from service.rpc.auth import authorize

STATUS = {
    ingest.CREATED: pb.Ack.CREATED,
    ingest.DUPLICATE: pb.Ack.DUPLICATE,
    ingest.CONFLICT: pb.Ack.CONFLICT,
    ingest.INVALID: pb.Ack.INVALID,
}
_END = object()


def to_submission(msg: pb.Record) -> Submission:
    """The proto record as the same dict the REST record part holds, checked by the same code."""
    images = [ImagePart(role=img.role, data=img.data) for img in msg.images]
    try:
        kind = msg.WhichOneof("kind")
        if kind is None:
            raise InvalidInput("kind: the record sets none of grasp, push, poke, views", field="kind")
        data = {"id": msg.id, "kind": kind, "robot_id": msg.robot_id, "meta": loads_strict(msg.meta_json or "{}", "meta_json")}
        if msg.HasField("object_id"):
            data["object_id"] = msg.object_id
        if msg.HasField("captured_at"):
            data["captured_at"] = msg.captured_at.ToDatetime(tzinfo=timezone.utc)
        if kind == "grasp":
            g = msg.grasp
            data["grasp"] = {"u": g.u, "v": g.v, "theta_deg": g.theta_deg, "success": g.success}
        elif kind == "push":
            p = msg.push
            data["push"] = {k: getattr(p, k) for k in ("x_start", "y_start", "x_final", "y_final", "z_height")}
        elif kind == "poke":
            data["poke"] = {"series": [(pt.t, pt.reading) for pt in msg.poke.series]}
        return Submission(record=parse_record(data), images=images)
    except ProblemError as e:
        return Submission(record=None, images=images, error=e)


def from_wire(raw: bytes) -> Submission:
    try:
        msg = pb.Record.FromString(raw)
    except DecodeError:
        return Submission(record=None, error=InvalidInput("record: not a curiosity.v1.Record message", field="record"))
    submission = to_submission(msg)
    submission.claimed_id = msg.id
    return submission


class IngestServicer:
    """`Ingest` takes serialised records (bytes): see `handler()`."""

    def __init__(self, db, store_pool, settings):
        self.db, self.pool, self.settings = db, store_pool, settings

    def handler(self) -> grpc.GenericRpcHandler:
        method = grpc.stream_stream_rpc_method_handler(self.Ingest, response_serializer=pb.Ack.SerializeToString)
        return grpc.method_handlers_generic_handler("curiosity.v1.IngestService", {"Ingest": method})

    async def Ingest(self, request_iterator, context):
        await authorize(context, self.db, self.settings, "ingest")
        budget = self.settings.grpc_max_stream_bytes
        window = asyncio.Semaphore(self.settings.grpc_stream_window)  # records read but not yet acked
        pending: asyncio.Queue = asyncio.Queue()  # (id, future) in order; then _END or a status

        async def read() -> None:
            used = 0
            try:
                async for raw in request_iterator:
                    used += len(raw)
                    if used > budget:
                        pending.put_nowait(grpc.StatusCode.RESOURCE_EXHAUSTED)
                        return
                    await window.acquire()
                    pending.put_nowait(self.pool.submit(raw))
            finally:
                pending.put_nowait(_END)

        reader = asyncio.create_task(read())
        index = 0
        try:
            while (item := await pending.get()) is not _END:
                if isinstance(item, grpc.StatusCode):
                    await context.abort(item, f"stream is over its budget of {budget} bytes: open a new stream for the rest")
                try:
                    outcome = await item
                except Unavailable as e:  # the client resends what was not acked
                    await context.abort(grpc.StatusCode.UNAVAILABLE, e.detail)
                reason = outcome.error.detail if outcome.error else ""
                if outcome.status == ingest.CONFLICT:
                    reason = f"id: interaction {outcome.id} was stored before with other content"
                yield pb.Ack(id=outcome.id, status=STATUS[outcome.status], reason=reason, index=index)
                index += 1
                window.release()
        finally:
            reader.cancel()
