"""IngestService: a bidirectional stream of records in and one ack per record out, in order.

The API process does not parse the records: it hands the bytes to the store processes
(curiosity.service.interactions.group_commit), which check and store them in chunks shared with
every other stream and REST request. An ack is sent only once its record is committed; a client that
reconnects resends what was not acked and gets `duplicate` for any record that was committed
before its ack was lost."""

import asyncio
from collections.abc import AsyncIterator

import grpc

from curiosity.service.errors import ProblemError
from curiosity.service.interactions import ingest
from curiosity.service.keys import KeyCache
from curiosity.service.rpc.auth import StreamKey
from curiosity.v1 import ingest_pb2 as pb

STATUS = {
    ingest.CREATED: pb.Ack.CREATED,
    ingest.DUPLICATE: pb.Ack.DUPLICATE,
    ingest.CONFLICT: pb.Ack.CONFLICT,
    ingest.INVALID: pb.Ack.INVALID,
}
_END = object()


class IngestServicer:
    """`Ingest` takes serialised records (bytes): see `handler()`."""

    def __init__(self, db, store_pool, keys: KeyCache, settings):
        self.db, self.pool, self.keys, self.settings = db, store_pool, keys, settings

    def handler(self) -> grpc.GenericRpcHandler:
        method: grpc.RpcMethodHandler[bytes, pb.Ack] = grpc.stream_stream_rpc_method_handler(
            self.Ingest, response_serializer=pb.Ack.SerializeToString
        )
        return grpc.method_handlers_generic_handler(
            "curiosity.v1.IngestService", {"Ingest": method}
        )

    async def Ingest(
        self, request_iterator: AsyncIterator[bytes], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.Ack]:
        key = StreamKey(context, self.keys, "ingest")
        if refused := await key.check(fresh=True):
            await context.abort(*refused)
        budget = self.settings.grpc_max_stream_bytes
        window = asyncio.Semaphore(
            self.settings.grpc_stream_window
        )  # records read but not yet acked
        pending: asyncio.Queue = (
            asyncio.Queue()
        )  # futures in order; then _END, or a (code, detail) to end with

        loop = asyncio.get_running_loop()
        last_read = [loop.time()]

        async def read() -> None:
            used = 0
            try:
                async for raw in request_iterator:
                    last_read[0] = loop.time()
                    used += len(raw)
                    if used > budget:
                        pending.put_nowait(
                            (
                                grpc.StatusCode.RESOURCE_EXHAUSTED,
                                f"stream is over its budget of {budget} bytes: open a new stream "
                                "for the rest",
                            )
                        )
                        return
                    await window.acquire()
                    # the key as of at most key_cache_s ago: a record read after a
                    # refusal is not stored
                    if refused := await key.check():
                        pending.put_nowait(refused)
                        return
                    pending.put_nowait(self.pool.submit(raw))
            finally:
                pending.put_nowait(_END)

        async def end_if_idle() -> None:  # an idle stream holds a connection and a task for nothing
            limit = self.settings.grpc_idle_timeout_s
            while (left := last_read[0] + limit - loop.time()) > 0:
                await asyncio.sleep(left)
            pending.put_nowait(
                (
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no record for {limit:g} s: stream ended (open a new one to send more)",
                )
            )

        reader = asyncio.create_task(read())
        idle = asyncio.create_task(end_if_idle())
        index = 0
        try:
            while (item := await pending.get()) is not _END:
                if isinstance(item, tuple):  # what was read before it is acked first
                    await context.abort(*item)
                try:
                    outcome = await item
                except (
                    ProblemError
                ) as e:  # storage full or unavailable: the client resends what was not acked
                    code = (
                        grpc.StatusCode.RESOURCE_EXHAUSTED
                        if e.status == 507
                        else grpc.StatusCode.UNAVAILABLE
                    )
                    await context.abort(code, e.detail)
                reason = outcome.error.detail if outcome.error else ""
                yield pb.Ack(
                    id=outcome.id, status=STATUS[outcome.status], reason=reason, index=index
                )
                index += 1
                window.release()
        finally:
            reader.cancel()
            idle.cancel()
