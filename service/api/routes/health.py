"""Liveness, readiness and metrics: open to all, no key needed."""

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

router = APIRouter(tags=["health"])


@router.get("/healthz")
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


@router.get("/readyz")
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
