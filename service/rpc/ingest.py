"""IngestService: a bidirectional stream of records in and one ack per record out.

Records that arrive together are stored together (one transaction, a savepoint each, through the
same domain function as POST /interactions), so a stream pays one commit per batch, not per record.
An ack is sent only after its record is committed."""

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


class IngestServicer(pbg.IngestServiceServicer):
    def __init__(self, db, blobs, settings):
        self.db, self.blobs, self.settings = db, blobs, settings

    def _store(self, submissions: list[Submission]) -> list[ingest.Outcome]:
        with self.db.session() as session:
            return ingest.ingest(session, self.blobs, submissions)

    async def Ingest(self, request_iterator, context):
        await authorize(context, self.db, self.settings, "ingest")
        budget = self.settings.grpc_max_stream_bytes
        queue: asyncio.Queue = asyncio.Queue(maxsize=4 * self.settings.grpc_batch_records)

        async def read():
            used = 0
            try:
                async for msg in request_iterator:
                    used += msg.ByteSize()
                    if used > budget:
                        await queue.put(grpc.StatusCode.RESOURCE_EXHAUSTED)
                        return
                    await queue.put(msg)
            finally:
                await queue.put(_END)

        reader = asyncio.create_task(read())
        index = 0
        try:
            while True:
                item = await queue.get()
                batch = []
                while item is not _END and not isinstance(item, grpc.StatusCode):
                    batch.append(item)
                    if len(batch) >= self.settings.grpc_batch_records or queue.empty():
                        break
                    item = queue.get_nowait()
                if batch:
                    outcomes = await asyncio.to_thread(self._store, [to_submission(m) for m in batch])
                    for msg, outcome in zip(batch, outcomes):
                        reason = outcome.error.detail if outcome.error else ""
                        if outcome.status == ingest.CONFLICT:
                            reason = f"id: interaction {msg.id} was stored before with other content"
                        yield pb.Ack(id=msg.id, status=STATUS[outcome.status], reason=reason, index=index)
                        index += 1
                if item is _END:
                    return
                if isinstance(item, grpc.StatusCode):
                    await context.abort(
                        item, f"stream is over its budget of {budget} bytes: open a new stream for the rest"
                    )
        finally:
            reader.cancel()
