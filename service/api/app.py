"""The FastAPI application: routes, error handlers and limits over one deployment's parts."""

import time

from fastapi import FastAPI, Request

from service import metrics
from service.api import problems
from service.api.limits import BodyLimit
from service.api.routes import health, interactions
from service.blobs import BlobStore, make_blob_store
from service.config import Settings, get_settings
from service.db import Database


def create_app(settings: Settings | None = None, db: Database | None = None, blobs: BlobStore | None = None) -> FastAPI:
    settings = settings or get_settings()
    app = FastAPI(
        title="Curiosity",
        version="0.1.0",
        description="Robots' interactions in; a learned visual representation out (Pinto et al., ECCV 2016).",
    )
    app.state.settings = settings
    app.state.db = db or Database(settings)
    app.state.blobs = blobs or make_blob_store(settings)
    problems.install(app)
    app.include_router(health.router)
    app.include_router(interactions.router)

    @app.middleware("http")
    async def _timing(request: Request, call_next):
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        metrics.REQUESTS.labels(
            request.method, getattr(route, "path", "unmatched"), str(response.status_code)
        ).observe(time.perf_counter() - start)
        return response

    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    return app
