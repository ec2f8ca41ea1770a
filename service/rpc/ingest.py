"""IngestService: a bidirectional stream of records in and one ack per record out, in order.

Records are checked in parallel as they arrive and stored through the same writer as
POST /interactions, so a stream's records share commits. An ack is sent only once its record is
committed; a client that reconnects resends what was not acked and gets `duplicate` for any
record that was committed before its ack was lost."""

import asyncio
from datetime import timezone

import grpc

from curiosity.v1 import ingest_pb2 as pb
from curiosity.v1 import ingest_pb2_grpc as pbg
from service import ingest
from service.errors import InvalidInput, ProblemError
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


def _prepared(msg: pb.Record) -> Submission:
    return ingest.prepare(to_submission(msg))


class IngestServicer(pbg.IngestServiceServicer):
    def __init__(self, db, writer, settings):
        self.db, self.writer, self.settings = db, writer, settings

    async def _store(self, msg: pb.Record) -> ingest.Outcome:
        submission = await asyncio.get_running_loop().run_in_executor(None, _prepared, msg)
        return await asyncio.wrap_future(self.writer.submit(submission))

    async def Ingest(self, request_iterator, context):
        await authorize(context, self.db, self.settings, "ingest")
        budget = self.settings.grpc_max_stream_bytes
        in_flight: asyncio.Queue = asyncio.Queue(maxsize=self.settings.grpc_stream_window)

        async def read():
            used = 0
            try:
                async for msg in request_iterator:
                    used += msg.ByteSize()
                    if used > budget:
                        await in_flight.put(grpc.StatusCode.RESOURCE_EXHAUSTED)
                        return
                    await in_flight.put((msg.id, asyncio.ensure_future(self._store(msg))))
            finally:
                await in_flight.put(_END)

        reader = asyncio.create_task(read())
        index = 0
        try:
            while (item := await in_flight.get()) is not _END:
                if isinstance(item, grpc.StatusCode):
                    await context.abort(item, f"stream is over its budget of {budget} bytes: open a new stream for the rest")
                record_id, task = item
                outcome = await task
                reason = outcome.error.detail if outcome.error else ""
                if outcome.status == ingest.CONFLICT:
                    reason = f"id: interaction {record_id} was stored before with other content"
                yield pb.Ack(id=record_id, status=STATUS[outcome.status], reason=reason, index=index)
                index += 1
        finally:
            reader.cancel()
