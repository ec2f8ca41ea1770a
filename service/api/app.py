"""The FastAPI application: routes, error handlers and limits over one deployment's parts."""

from fastapi import FastAPI

from service.api import problems
from service.api.middleware import AuthFirst, BodyLimit, BodyTimeout, RequestTimer, SecurityHeaders
from service.api.routes import dashboard, health, inference, interactions, jobs, models
from service.storage.blobs import BlobStore, make_blob_store
from service.config import Settings, get_settings
from service.storage.db import Database
from service.serving.model_server import ModelServer
from service.interactions.group_commit import StorePool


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
    app.state.store = StorePool(settings, app.state.db, app.state.blobs)
    app.state.models = ModelServer(app.state.db, app.state.blobs, settings)
    problems.install(app)
    app.include_router(health.router)
    app.include_router(interactions.router)
    app.include_router(jobs.router)
    app.include_router(dashboard.router)  # the dashboard at / (static files, service/dashboard/)
    app.include_router(models.router)
    app.include_router(inference.router)

    # outermost last: timing and headers see every answer; a key is checked before any body is read
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(BodyTimeout, timeout_s=settings.body_timeout_s)
    app.add_middleware(AuthFirst, db=app.state.db, admin_key=settings.admin_key)
    app.add_middleware(SecurityHeaders)
    app.add_middleware(RequestTimer)
    return app
