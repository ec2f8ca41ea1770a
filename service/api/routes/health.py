"""Liveness, readiness and metrics: open to all, no key needed."""

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.api.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers (no key needed)")
def healthz():
    return {"status": "ok"}


def check_ready(state) -> dict[str, str]:
    checks = {}
    try:
        with state.db.read() as session:
            session.execute(text("SELECT 1"))
        checks["database"] = "ok"
    except Exception as e:  # readiness reports any failure, whatever its kind
        checks["database"] = f"unreachable: {type(e).__name__}: {e}"[:300]
    try:
        state.blobs.ping()
        checks["blobs"] = "ok"
    except Exception as e:
        checks["blobs"] = f"unreachable: {type(e).__name__}: {e}"[:300]
    return checks


@router.get("/readyz", response_model=Readiness, summary="Readiness: the database and blob store answer (no key needed)",
            description="503 with the same body when one does not. What is served (model, retrieval index) is "
                        "reported, not required: a fresh deployment takes records before any model exists.",
            responses={503: {"model": Readiness, "description": "The database or the blob store does not answer"}})
async def readyz(request: Request):
    checks = await run_in_threadpool(check_ready, request.app.state)
    ready = all(v == "ok" for v in checks.values())
    # serving is reported, not required: a fresh deployment must take records before any model exists
    checks["model"] = request.app.state.models.status
    checks["retrieval"] = request.app.state.models.retrieval_status
    return JSONResponse({"ready": ready, "checks": checks}, status_code=200 if ready else 503)


@router.get("/metrics", include_in_schema=False)
def metrics():
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
