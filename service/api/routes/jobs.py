"""Jobs over REST: start training or evaluation, watch, cancel, stream events. A job is its key's:
a key other than an admin lists, watches and cancels only the jobs it started (404 for others')."""

import asyncio
import json
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from sse_starlette.sse import EventSourceResponse
from starlette.concurrency import run_in_threadpool

from curiosity.service.api import progress as progress_of
from curiosity.service.api.deps import (
    ReadSessionDep,
    SessionDep,
    SettingsDep,
    read_principal,
    require,
)
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import JobAccepted, JobList, JobRead, StudyAccepted, StudyRead
from curiosity.service.errors import Conflict, Forbidden, NotFound, Unauthorized
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs import loops, studies
from curiosity.service.jobs.presets import PAPER_TASKS
from curiosity.service.keys import Principal
from curiosity.service.models import registry
from curiosity.service.storage.tables import Job

router = APIRouter(tags=["jobs"])

TRAIN_EXAMPLE = {
    "preset": "cpu",
    "tasks": list(PAPER_TASKS),
    "stage1_iters": 300,
    "stage2_cycles": 150,
    "batch_size": 32,
    "seed": 0,
    "evaluate": True,
}


def _accepted(job) -> JSONResponse:
    return JSONResponse(
        {"job_id": job.id, "status": job.status},
        status_code=202,
        headers={"Location": f"/jobs/{job.id}"},
    )


TrainKey = Annotated[Principal, require("train")]


@router.post(
    "/jobs/train",
    status_code=202,
    response_model=JobAccepted,
    summary="Train a model on the stored interactions",
    description="Every field is optional: the preset gives the rest. 422 names the field, or the "
    "task that has no records to learn from. Watch the job with GET /jobs/{id} or its events.",
    responses=errors(*AUTH, 413, 422, 429),
)
def post_train(
    session: SessionDep,
    settings: SettingsDep,
    key: TrainKey,
    # an optional body: `| None` would put null in the body's OpenAPI schema
    body: Annotated[
        jobs.TrainJobIn, Body(openapi_examples={"cpu": {"value": TRAIN_EXAMPLE}})
    ] = None,  # type: ignore[assignment]
):
    config = jobs.parse_train_config(session, body.model_dump(exclude_unset=True) if body else {})
    return _accepted(
        jobs.start_job(session, settings, kind="train", config=config, owner=key.owner)
    )


# the body is checked by curiosity.service.jobs.studies (per variant, as POST /jobs/train checks it)
STUDY_BODY = {
    "requestBody": {
        "required": False,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/StudyJobIn"}}},
    }
}


@router.post(
    "/jobs/study",
    status_code=202,
    response_model=StudyAccepted,
    summary="Run the paper's comparison",
    description="One training job per variant (all tasks, identity only, auto-encoder, each "
    "'except one task') and seed, compiled into one table when the last ends (GET "
    "/studies/{id}/table).",
    openapi_extra=STUDY_BODY,
    responses=errors(*AUTH, 413, 422, 429),
)
def post_study(
    session: SessionDep,
    settings: SettingsDep,
    key: TrainKey,
    body: Annotated[dict[str, Any] | None, Body(include_in_schema=False)] = None,
):
    study = studies.start_study(session, settings, body or {}, owner=key.owner)
    return JSONResponse(
        {"study_id": study.id, "jobs": study.jobs},
        status_code=202,
        headers={"Location": f"/studies/{study.id}"},
    )


def _study(session, study_id: str, key: Principal):
    """A study is its jobs': 404 for a key that did not start them (but an admin)."""
    study = studies.get_study(session, study_id)
    if not jobs.owns(session, key.jobs_of, study.jobs.values()):
        raise NotFound(f"no study with id {study_id}", field="id")
    return study


@router.get(
    "/studies/{study_id}",
    response_model=StudyRead,
    summary="A study: its jobs and, once they have ended, its table",
    responses=errors(*AUTH, 404),
)
def get_study(session: ReadSessionDep, key: TrainKey, study_id: str):
    return studies.to_dict(session, _study(session, study_id, key))


class MarkdownResponse(PlainTextResponse):
    media_type = "text/markdown"


@router.get(
    "/studies/{study_id}/table",
    response_class=MarkdownResponse,
    summary="A study's table as Markdown (?format=md) or CSV (?format=csv)",
    responses={
        200: {
            "description": "The compiled comparison",
            "content": {
                "text/markdown": {"schema": {"type": "string"}},
                "text/csv": {"schema": {"type": "string"}},
            },
        },
        **errors(*AUTH, 404, 409, 422, s409="The study is still running"),
    },
)
def get_study_table(
    session: ReadSessionDep,
    key: TrainKey,
    study_id: str,
    format: Annotated[str, Query(pattern="^(md|csv)$")] = "md",
):
    study = _study(session, study_id, key)
    if not study.table:
        raise Conflict(f"study {study_id} is still running", field="id")
    if format == "csv":
        return PlainTextResponse(study.csv, media_type="text/csv")
    return PlainTextResponse(study.markdown, media_type="text/markdown")


@router.post(
    "/jobs/loop",
    status_code=202,
    response_model=JobAccepted,
    summary=(
        "Run rounds of the curiosity loop: grasp with the served model, fine-tune, serve "
        "only if better"
    ),
    description="Round 0 collects random grasps in the simulator and trains the grasp task; each "
    "later round collects with the policy through the served model's grasp map, fine-tunes from it "
    "on every grasp so far (a training job per round) and promotes the new model only if its "
    "validation grasp AUC did not fall. Each round's figures are a `round` event and, at the end, "
    "the job's `result`. 422 names the field.",
    responses=errors(*AUTH, 404, 413, 422, 429),
)
def post_loop(
    session: SessionDep,
    settings: SettingsDep,
    key: TrainKey,
    # an optional body: `| None` would put null in the body's OpenAPI schema
    body: loops.LoopJobIn = None,  # type: ignore[assignment]
):
    config = loops.parse_loop_config(session, body.model_dump(exclude_unset=True) if body else {})
    return _accepted(jobs.start_job(session, settings, kind="loop", config=config, owner=key.owner))


@router.post(
    "/jobs/evaluate",
    status_code=202,
    response_model=JobAccepted,
    summary="Evaluate a trained model on the held-out objects",
    responses=errors(*AUTH, 404, 413, 422, 429),
)
def post_evaluate(
    session: SessionDep, settings: SettingsDep, key: TrainKey, body: jobs.EvaluateJobIn
):
    registry.get_model(session, body.model_id)
    return _accepted(
        jobs.start_job(
            session, settings, kind="evaluate", config={"model_id": body.model_id}, owner=key.owner
        )
    )


@router.get(
    "/jobs",
    response_model=JobList,
    summary="Jobs, newest first (filter by status): the key's own, or every key's for an admin",
    responses=errors(*AUTH, 422),
)
def get_jobs(
    session: ReadSessionDep,
    key: TrainKey,
    status: str | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
):
    items = jobs.list_jobs(session, status=status, limit=limit, owner=key.jobs_of)
    for item in items:  # only a running job's phase reads its events
        item.update(
            progress_of.describe(session, session.get_one(Job, item["id"]))
            if item["status"] == jobs.RUNNING
            else progress_of.describe_ended(item["status"])
        )
    return {"items": items}


@router.get(
    "/jobs/{job_id}",
    response_model=JobRead,
    summary="A job: status, progress, per-task losses, its model",
    responses=errors(*AUTH, 404),
)
def get_job(session: ReadSessionDep, key: TrainKey, job_id: str):
    job = jobs.get_job(session, job_id, key.jobs_of)
    return jobs.to_dict(job) | progress_of.describe(session, job)


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobRead,
    summary="Cancel a job: a queued one ends now, a running one at its next step",
    responses=errors(*AUTH, 404, 409, s409="The job has already ended"),
)
def post_cancel(session: SessionDep, key: TrainKey, job_id: str):
    job = jobs.cancel(session, job_id, key.jobs_of)
    return jobs.to_dict(job) | progress_of.describe(session, job)


@router.get(
    "/jobs/{job_id}/events",
    dependencies=[require("train")],
    response_class=EventSourceResponse,
    summary="A job's live events (server-sent events)",
    description="Status changes, progress, per-task losses and log lines as they happen; `after` "
    "resumes after an event id. The stream ends when the job has ended, or when its key is revoked "
    "(read again at each poll, every half second).",
    responses={
        200: {
            "description": "An event stream",
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
        },
        **errors(*AUTH, 404),
    },
)
async def get_events(
    request: Request, job_id: str, after: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0
):
    db = request.app.state.db

    def poll(cursor: int):
        with db.read() as session:
            key = read_principal(request, session).require(
                "train"
            )  # each poll: a revoked key ends the stream
            job = jobs.get_job(session, job_id, key.jobs_of)
            return job.status, [
                (e.seq, e.type, e.data) for e in jobs.events_after(session, job_id, cursor)
            ]

    await run_in_threadpool(poll, after)  # 404 before the stream starts

    async def stream():
        cursor = after
        while not await request.is_disconnected():
            try:
                status, events = await run_in_threadpool(poll, cursor)
            except (Unauthorized, Forbidden, NotFound):
                return  # the answer has begun: it ends, and the client's next request is refused
            for seq, type_, data in events:
                cursor = seq
                yield {"id": str(seq), "event": type_, "data": json.dumps(data)}
            if status in jobs.TERMINAL and not events:
                return
            await asyncio.sleep(0.5)

    return EventSourceResponse(stream(), ping=15)
