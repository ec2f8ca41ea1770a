"""The FastAPI application: routes, error handlers and limits over one deployment's parts."""

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from curiosity.service.api import problems, schemas
from curiosity.service.api.middleware import (
    AuthFirst,
    BodyLimit,
    BodyTimeout,
    RequestTimer,
    SecurityHeaders,
)
from curiosity.service.api.routes import (
    dashboard,
    docs,
    exports,
    health,
    inference,
    interactions,
    jobs,
    keys,
    models,
)
from curiosity.service.config import Settings, get_settings
from curiosity.service.interactions.group_commit import StorePool
from curiosity.service.interactions.schema import RecordIn
from curiosity.service.jobs import collector
from curiosity.service.keys import KeyCache
from curiosity.service.serving.model_server import ModelServer
from curiosity.service.storage.blobs import BlobStore, make_blob_store
from curiosity.service.storage.db import Database
from curiosity.service.version import __version__


def create_app(
    settings: Settings | None = None, db: Database | None = None, blobs: BlobStore | None = None
) -> FastAPI:
    settings = settings or get_settings()
    app = FastAPI(
        title="Curiosity",
        version=__version__,
        description=DESCRIPTION,
        docs_url=None,  # served by routes.docs, with local assets
        redoc_url=None,
        generate_unique_id_function=lambda route: (
            route.name
        ),  # operationIds: the route functions' names
        openapi_tags=TAGS,
    )
    app.state.settings = settings
    app.state.db = db or Database(settings)
    app.state.blobs = blobs or make_blob_store(settings)
    app.state.store = StorePool(settings, app.state.db, app.state.blobs)
    app.state.models = ModelServer(app.state.db, app.state.blobs, settings)
    app.state.keys = KeyCache(app.state.db, settings.admin_key, settings.key_cache_s)
    problems.install(app)
    app.include_router(health.router)
    app.include_router(interactions.router)
    app.include_router(jobs.router)
    app.include_router(exports.router)
    app.include_router(dashboard.router)  # the dashboard at / (static files, service/dashboard/)
    app.include_router(models.router)
    app.include_router(inference.router)
    app.include_router(keys.router)
    app.include_router(docs.router)
    app.openapi = lambda: openapi(app)  # type: ignore[method-assign]  # FastAPI's way to extend it
    collector.watch_jobs(app.state.db)

    # outermost last: timing and headers see every answer; a key is checked before any body is read
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(BodyTimeout, timeout_s=settings.body_timeout_s)
    app.add_middleware(
        AuthFirst,
        keys=app.state.keys,
        admin_key=settings.admin_key,
        max_bytes=settings.max_body_bytes,
        timeout_s=settings.body_timeout_s,
    )
    app.add_middleware(SecurityHeaders)
    app.add_middleware(RequestTimer, access_log=settings.access_log)
    return app


TAGS = [
    {
        "name": "interactions",
        "description": "Ingest: robots' records and their images in, and read back",
    },
    {"name": "jobs", "description": "Training, evaluation and analysis jobs run by the workers"},
    {
        "name": "exports",
        "description": "The interaction dataset out as Hugging Face parquet or WebDataset shards, "
        "made by a worker job and downloaded file by file",
    },
    {"name": "models", "description": "Trained models: their figures, artifacts and promotion"},
    {
        "name": "inference",
        "description": "The promoted model: embeddings, nearest neighbours, grasp maps",
    },
    {"name": "keys", "description": "API keys and their scopes (admin)"},
    {
        "name": "health",
        "description": "Liveness, readiness, metrics and the problems this service answers: no key",
    },
]

DESCRIPTION = """\
Robots' interactions in; a learned visual representation out (Pinto et al., ECCV 2016).

Every route but `/healthz`, `/readyz` and `/metrics` needs `Authorization: Bearer <key>` (the
Authorize button). Every error is `application/problem+json`: `type` (a path here that says
what the problem means, `GET /problems`), `title`, `status`, `detail`, and `errors` naming each
bad field. gRPC twins of ingest and inference: `proto/curiosity/v1/`."""


def openapi(app: FastAPI) -> dict:
    """FastAPI's document, with the schemas that routes name by reference (Problem, the bodies
    they read themselves); built once."""
    if app.openapi_schema is None:
        spec = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=app.openapi_tags,
        )
        spec = problems.add_schemas(
            spec, schemas.Problem, schemas.StudyJobIn, schemas.RetrieveQuery, RecordIn
        )
        app.openapi_schema = problems.every_answer(problems.problems_only(spec))
    return app.openapi_schema
