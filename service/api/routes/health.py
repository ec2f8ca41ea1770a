"""Liveness, readiness and metrics: open to all, no key needed."""

import logging
import os
import shutil
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from curiosity.service.api.problems import catalogue, errors
from curiosity.service.api.schemas import Health, ProblemList, ProblemMeaning, Readiness
from curiosity.service.errors import NotFound, Unavailable
from curiosity.service.keys import authenticate
from curiosity.service.storage.blobs import corrupt_seen
from curiosity.service.version import __version__

log = logging.getLogger("curiosity.health")

router = APIRouter(tags=["health"])


@router.get(
    "/healthz", response_model=Health, summary="Liveness: the process answers (no key needed)"
)
async def healthz():  # async: a sync route pays a thread-pool hop, most of its cost
    return {"status": "ok", "service": "curiosity", "version": __version__, "pid": os.getpid()}


def _local_paths(state) -> list[Path]:
    """The folders on this machine that records are written to: the SQLite
    file's, the blob folder."""
    paths = []
    if state.db.url.startswith("sqlite:///"):
        paths.append(Path(state.db.url.removeprefix("sqlite:///")).parent)
    root = getattr(state.blobs, "root", None)
    if root is not None:
        paths.append(Path(root))
    return paths


def corrupt_blobs() -> str:
    """The corrupt blobs this process has read (never served; reported, not required: the rest
    is served all the same), or "none seen"."""
    seen = corrupt_seen()
    if not seen:
        return "none seen"
    return (
        f"{len(seen)} seen, not served: "
        + ", ".join(seen[-5:])
        + (", ..." if len(seen) > 5 else "")
    )


def check_ready(state) -> dict[str, str]:
    """Each part "ok" or what is wrong, in words that carry no path or exception text (those go to
    the log)."""
    checks = {}
    try:
        with state.db.read() as session:
            session.execute(text("SELECT 1"))
        checks["database"] = "ok" if state.db.writable() else "read-only"
    except Exception:  # readiness reports any failure, whatever its kind
        log.exception("readiness: the database is unreachable")
        checks["database"] = "unreachable"
    try:
        state.blobs.ping()
        checks["blobs"] = "ok"
    except Exception:
        log.exception("readiness: the blob store is unreachable")
        checks["blobs"] = "unreachable"
    least = state.settings.min_free_bytes
    try:
        free = min((shutil.disk_usage(p).free for p in _local_paths(state)), default=None)
    except OSError:
        free = 0
    if free is not None:
        checks["disk"] = (
            "ok"
            if free >= least
            else f"{free // 2**20} MiB free, under the {least // 2**20} MiB needed"
        )
    return checks


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness: for ingest (the default), inference or retrieval (no key needed)",
    description="`ready` is for what `?for=` names; 503 with the same body when it is not. The "
    "default, `ingest`, needs the database, the blob store and disk space, and no model: a fresh "
    "deployment takes records before any model exists, so a load balancer in front of robots sends "
    "them here from the start. `inference` (/embed, /graspmap) needs a promoted model loaded as "
    "well, and `retrieval` (/retrieve) its index: point the health check of a pool that serves "
    "applications at `/readyz?for=inference` or `?for=retrieval`. `ready_for` says all three.",
    responses={
        503: {
            "model": Readiness,
            "description": "Not ready for what `?for=` names: `checks` says why",
        }
    },
)
async def readyz(
    request: Request,
    need: Annotated[
        Literal["ingest", "inference", "retrieval"],
        Query(alias="for", description="What the caller needs ready"),
    ] = "ingest",
):
    checks = await run_in_threadpool(check_ready, request.app.state)
    ingest = all(v == "ok" for v in checks.values())
    models = request.app.state.models
    checks["model"] = models.status
    checks["retrieval"] = models.retrieval_status
    checks["corrupt_blobs"] = corrupt_blobs()
    try:
        models.retrieval()
        answers_retrieval = True
    except Unavailable:
        answers_retrieval = False
    ready_for = {
        "ingest": ingest,
        "inference": ingest and models.engine is not None,
        "retrieval": ingest and answers_retrieval,
    }
    ready = ready_for[need]
    return JSONResponse(
        {"ready": ready, "ready_for": ready_for, "checks": checks},
        status_code=200 if ready else 503,
    )


@router.get(
    "/metrics",
    summary="Prometheus metrics: requests, ingest, jobs, the served model",
    response_class=Response,
    responses={
        200: {
            "content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}},
            "description": "Prometheus' text format",
        },
        **errors(401, s401="CURIOSITY_METRICS_REQUIRE_KEY is set and no valid key was sent"),
    },
)
def metrics(request: Request):
    """Open by default (a Prometheus scraper on a private network); any valid key when
    CURIOSITY_METRICS_REQUIRE_KEY is set."""
    state = request.app.state
    if state.settings.metrics_require_key:
        with state.db.read() as session:
            authenticate(session, request.headers.get("authorization"), state.settings.admin_key)
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)


@router.get(
    "/problems",
    response_model=ProblemList,
    summary="Every problem this service answers: its type, title, status and meaning",
)
def list_problems():
    return JSONResponse({"problems": list(catalogue().values())})


@router.get(
    "/problems/{slug}",
    response_model=ProblemMeaning,
    summary="What one problem means (the `type` of an error answer)",
    responses=errors(404),
)
def one_problem(slug: str):
    known = catalogue()
    if slug not in known:
        raise NotFound(f"no problem {slug!r} (GET /problems lists them)", field="slug")
    return JSONResponse(known[slug])
