"""The gRPC server: IngestService, InferenceService, the standard health service and reflection."""

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from curiosity.v1 import inference_pb2, inference_pb2_grpc, ingest_pb2
from service.rpc.inference import InferenceServicer
from service.rpc.ingest import IngestServicer


def build_server(db, store_pool, models, settings, host: str, port: int) -> tuple[grpc.aio.Server, int]:
    """A started-to-be server bound to host:port (0 picks a free port); returns it and its port."""
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", settings.grpc_max_message_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_message_bytes),
        ]
    )
    server.add_generic_rpc_handlers([IngestServicer(db, store_pool, settings).handler()])
    inference_pb2_grpc.add_InferenceServiceServicer_to_server(InferenceServicer(db, models, settings), server)
    health = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    names = [ingest_pb2.DESCRIPTOR.services_by_name["IngestService"].full_name,
             inference_pb2.DESCRIPTOR.services_by_name["InferenceService"].full_name]
    server.health = health  # set SERVING once started
    server.service_names = names
    reflection.enable_server_reflection([*names, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                                         reflection.SERVICE_NAME], server)
    bound = server.add_insecure_port(f"{host}:{port}")
    return server, bound


async def mark_serving(server: grpc.aio.Server) -> None:
    for name in ["", *server.service_names]:
        await server.health.set(name, health_pb2.HealthCheckResponse.SERVING)
