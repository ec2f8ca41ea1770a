"""The model registry over REST: tables, artifacts, promotion (serve it), analysis. Models are the
deployment's shared products: any infer or train key reads every one, and any train key promotes
one or starts its analysis; the jobs those start are that key's (its queue limit counts them)."""

from typing import Annotated

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

from curiosity.service.api.deps import BlobsDep, ReadSessionDep, SessionDep, SettingsDep, require
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import Analysis, JobAccepted, ModelList, ModelRead, Promoted
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.keys import Principal
from curiosity.service.models import registry, verdicts
from curiosity.service.models.card import model_card
from curiosity.service.storage.tables import Job

router = APIRouter(tags=["models"])
TrainKey = Annotated[Principal, require("train")]


@router.get(
    "/models",
    dependencies=[require("infer", "train")],
    response_model=ModelList,
    response_model_exclude_unset=True,
    summary="Trained models, newest first, and which one is served",
    responses=errors(*AUTH),
)
def get_models(session: ReadSessionDep):
    listing = registry.list_models(session)
    for item in listing["items"]:
        item["metrics"] = verdicts.marked(item["metrics"])
    return listing


@router.get(
    "/models/{model_id}",
    dependencies=[require("infer", "train")],
    response_model=ModelRead,
    response_model_exclude_unset=True,
    summary=(
        "A model: its evaluation against the baselines, its verification, config, artifacts "
        "and provenance"
    ),
    responses=errors(*AUTH, 404),
)
def get_model(session: ReadSessionDep, model_id: str):
    model = registry.describe(session, model_id)
    # a comparison with no interval says "not computed" and why, not the stored "inside the noise"
    model["metrics"] = verdicts.marked(model["metrics"])
    return model


@router.get(
    "/models/{model_id}/artifacts/{name}",
    dependencies=[require("infer", "train")],
    response_class=Response,
    summary="A model's file: embed.onnx, grasp.onnx or checkpoint.pt",
    responses={
        200: {
            "description": "The file",
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
        },
        **errors(*AUTH, 404),
    },
)
def get_artifact(session: ReadSessionDep, blobs: BlobsDep, model_id: str, name: str):
    key = registry.artifact_key(registry.get_model(session, model_id), name)
    return Response(
        blobs.get(key),
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


@router.get(
    "/models/{model_id}/card",
    dependencies=[require("infer", "train")],
    response_class=Response,
    summary=(
        "A model's card in Markdown: its data, config, figures with intervals, baselines and "
        "known limits"
    ),
    responses={
        200: {
            "description": "The card",
            "content": {"text/markdown": {"schema": {"type": "string"}}},
        },
        **errors(*AUTH, 404),
    },
)
def get_card(session: ReadSessionDep, model_id: str):
    model = registry.get_model(session, model_id)
    job = session.get(Job, model.job_id) if model.job_id else None
    return Response(model_card(model, job), media_type="text/markdown; charset=utf-8")


@router.post(
    "/models/{model_id}/promote",
    response_model=Promoted,
    summary="Serve this model from every API process",
    description="Every API process serves it within CURIOSITY_MODEL_REFRESH_S; if it has no "
    "retrieval index yet, a worker builds one (`index_job_id`, the promoting key's job) and "
    "/retrieve answers 503 until then. 429 (nothing promoted) if that job would pass the "
    "key's limit.",
    responses=errors(*AUTH, 404, 429, s404="No such model, or it has no exported ONNX files"),
)
async def post_promote(
    request: Request, session: SessionDep, settings: SettingsDep, key: TrainKey, model_id: str
):
    model = registry.promote(session, model_id, commit=False)
    index = None
    if model.gallery:
        session.commit()
    else:  # the promotion commits with its index job, or (429) not at all
        index = jobs.start_job(
            session, settings, kind="index", config={"model_id": model.id}, owner=key.owner
        )
    request.app.state.models.wake()
    return {
        "id": model.id,
        "promoted_at": registry.to_dict(model, model.id)["promoted_at"],
        "index_job_id": index.id if index else None,
    }


@router.get(
    "/models/{model_id}/analysis",
    dependencies=[require("infer", "train")],
    response_model=Analysis,
    summary="A model's analysis: top-activating units and conv5 neighbours, once computed",
    responses=errors(*AUTH, 404),
)
def get_analysis(session: ReadSessionDep, model_id: str):
    model = registry.get_model(session, model_id)
    if model.analysis:
        return {"status": "ready", **model.analysis}
    running = jobs.latest_for_model(session, "analysis", model_id)
    if running is not None and running.status in (jobs.QUEUED, jobs.RUNNING):
        return {"status": "running", "job_id": running.id}
    return {"status": "missing", "job_id": running.id if running else None}


@router.post(
    "/models/{model_id}/analysis",
    status_code=202,
    response_model=JobAccepted,
    summary="Compute a model's analysis (a worker job of the key's)",
    responses=errors(*AUTH, 404, 429),
)
def post_analysis(session: SessionDep, settings: SettingsDep, key: TrainKey, model_id: str):
    registry.get_model(session, model_id)
    job = jobs.start_job(
        session, settings, kind="analysis", config={"model_id": model_id}, owner=key.owner
    )
    return JSONResponse({"job_id": job.id, "status": job.status}, status_code=202)
