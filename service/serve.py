"""`curiosity serve`: REST (uvicorn) and gRPC in one process, one event loop, one set of parts."""

import logging

import uvicorn

from service.api.app import create_app
from service.config import Settings
from service.rpc.server import build_server, mark_serving

log = logging.getLogger("curiosity.serve")


async def serve(settings: Settings) -> None:
    app = create_app(settings)
    state = app.state
    grpc_server, grpc_port = build_server(state.db, state.writer, settings, settings.host, settings.grpc_port)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", lifespan="off")
    rest = uvicorn.Server(config)
    await grpc_server.start()
    await mark_serving(grpc_server)
    print(f"curiosity: REST on http://{settings.host}:{settings.port}  gRPC on {settings.host}:{grpc_port}  "
          f"data in {settings.data_dir}", flush=True)
    try:
        await rest.serve()  # returns on SIGINT/SIGTERM
    finally:
        await grpc_server.stop(grace=5)
        state.writer.close()
        state.db.dispose()
