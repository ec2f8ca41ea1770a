"""The gRPC server: IngestService, InferenceService, the standard health service and reflection;
every call counted by method and status code."""

import asyncio
import inspect

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from curiosity.service import metrics
from curiosity.service.rpc.inference import InferenceServicer
from curiosity.service.rpc.ingest import IngestServicer
from curiosity.v1 import inference_pb2, inference_pb2_grpc, ingest_pb2

# the services the health service reports on, beside the server as a whole ("")
SERVICE_NAMES = [
    ingest_pb2.DESCRIPTOR.services_by_name["IngestService"].full_name,
    inference_pb2.DESCRIPTOR.services_by_name["InferenceService"].full_name,
]


def build_server(
    db, store_pool, models, keys, settings, host: str, port: int
) -> tuple[grpc.aio.Server, int, health_aio.HealthServicer]:
    """A started-to-be server bound to host:port (0 picks a free port); returns it, its port and
    its health service (mark_serving, follow_models). `keys` is the process's KeyCache, which
    the REST app checks callers against too."""
    server = grpc.aio.server(
        interceptors=[Counted()],
        options=[
            ("grpc.max_receive_message_length", settings.grpc_max_message_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_message_bytes),
            ("grpc.so_reuseport", 0),  # a port in use is an error, not a second server sharing it
            # a connection must finish its handshake as a REST one sends its headers, and one that
            # holds no call is closed (an idle Ingest stream is ended by the servicer)
            ("grpc.server_handshake_timeout_ms", int(settings.header_timeout_s * 1000)),
            ("grpc.max_connection_idle_ms", int(settings.grpc_idle_timeout_s * 1000)),
        ],
    )
    server.add_generic_rpc_handlers([IngestServicer(db, store_pool, keys, settings).handler()])
    inference_pb2_grpc.add_InferenceServiceServicer_to_server(
        InferenceServicer(keys, models, settings), server
    )
    health = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    reflection.enable_server_reflection(
        [
            *SERVICE_NAMES,
            health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
            reflection.SERVICE_NAME,
        ],
        server,
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    return server, bound, health  # the health service says SERVING once started


INFERENCE = "curiosity.v1.InferenceService"


async def mark_serving(health: health_aio.HealthServicer) -> None:
    """The server and IngestService serve once started; InferenceService only once a model is
    promoted (`follow_models`), as /readyz reports it."""
    for name in ["", *SERVICE_NAMES]:
        serving = name != INFERENCE
        await health.set(
            name,
            health_pb2.HealthCheckResponse.SERVING
            if serving
            else health_pb2.HealthCheckResponse.NOT_SERVING,
        )


async def follow_models(health: health_aio.HealthServicer, models, interval_s: float) -> None:
    """Keep InferenceService's health in step with whether this process serves a model."""
    serving = None
    while True:
        now = models.engine is not None
        if now != serving:
            await health.set(
                INFERENCE,
                health_pb2.HealthCheckResponse.SERVING
                if now
                else health_pb2.HealthCheckResponse.NOT_SERVING,
            )
            serving = now
        await asyncio.sleep(interval_s)


def _code(context, error: BaseException | None) -> str:
    code = context.code()
    if code is None:
        code = grpc.StatusCode.OK if error is None else grpc.StatusCode.UNKNOWN
    return code.name if isinstance(code, grpc.StatusCode) else str(code)


class Counted(grpc.aio.ServerInterceptor):
    """curiosity_grpc_requests_total{method, code} for every call (the health and reflection
    services' too)."""

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None:
            return None
        method = details.method
        if handler.unary_unary is not None:
            inner = handler.unary_unary

            async def unary(request, context):
                error = None
                try:
                    return await inner(request, context)
                except BaseException as e:
                    error = e
                    raise
                finally:
                    metrics.GRPC_REQUESTS.labels(method, _code(context, error)).inc()

            return handler._replace(unary_unary=unary)
        for kind in ("stream_stream", "unary_stream"):  # both answer with a stream: one wrapper
            inner_stream = getattr(handler, kind)
            if inner_stream is None or not inspect.isasyncgenfunction(inner_stream):
                continue

            async def stream(request_or_iterator, context, inner_stream=inner_stream):
                error = None
                try:
                    async for response in inner_stream(request_or_iterator, context):
                        yield response
                except BaseException as e:
                    error = e
                    raise
                finally:
                    metrics.GRPC_REQUESTS.labels(method, _code(context, error)).inc()

            return handler._replace(**{kind: stream})
        return handler
