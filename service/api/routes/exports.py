"""Exports over REST: a worker writes the interaction dataset in a standard format
(curiosity.service.exchange) into the blob store, file by file; the job's result lists the files
and each is downloaded by name. An export is its key's, as every job is."""

from typing import Annotated, Literal

from fastapi import APIRouter, Path
from fastapi.responses import JSONResponse, Response
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

from curiosity.service.api import progress as progress_of
from curiosity.service.api.deps import BlobsDep, ReadSessionDep, SessionDep, SettingsDep, require
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import JobAccepted, JobRead
from curiosity.service.errors import Conflict, NotFound
from curiosity.service.exchange.records import Selection, check_snapshot
from curiosity.service.interactions.schema import KINDS, Kind
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.keys import Principal

router = APIRouter(tags=["exports"])
TrainKey = Annotated[Principal, require("train")]
MEDIA = {
    ".parquet": "application/vnd.apache.parquet",
    ".tar": "application/x-tar",
    ".md": "text/markdown",
}


class ExportIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    format: Literal["hf", "webdataset"] = Field(
        description="hf: parquet files `datasets` loads; webdataset: tar shards"
    )
    kinds: list[Kind] | None = Field(None, min_length=1, description="Default: every kind")
    robot: str | None = Field(None, max_length=128, description="Only this robot's records")
    since: AwareDatetime | None = Field(
        None, description="Only records captured at or after this time"
    )
    split: Literal["train", "validation", "eval"] | None = None
    snapshot: str | None = Field(
        None, max_length=36, description="A training job's id: exactly its dataset snapshot"
    )
    shard_mb: float | None = Field(
        None,
        gt=0,
        le=1024,
        description="A file ends once it passes this size (default: CURIOSITY_EXPORT_SHARD_MB)",
    )
    license: str = Field("other", max_length=64, description="The dataset card's licence field")


@router.post(
    "/exports",
    status_code=202,
    response_model=JobAccepted,
    summary="Export the stored interactions (a worker job)",
    description="The records the filters name, as Hugging Face parquet files or WebDataset tar "
    "shards with a dataset card. Watch GET /exports/{id}; its result lists the files to download.",
    responses=errors(
        *AUTH, 404, 413, 422, 429, s404="The snapshot names no job that fixed a dataset"
    ),
)
def post_export(session: SessionDep, settings: SettingsDep, key: TrainKey, body: ExportIn):
    sel = Selection(
        kinds=tuple(body.kinds or KINDS),
        robot=body.robot,
        since=body.since,
        split=body.split,
        snapshot=body.snapshot,
    )
    check_snapshot(session, sel)
    config = {
        "format": body.format,
        "selection": sel.to_dict(),
        "license": body.license,
        "shard_bytes": int((body.shard_mb or settings.export_shard_mb) * 1e6),
    }
    job = jobs.start_job(session, settings, kind="export", config=config, owner=key.owner)
    return JSONResponse(
        {"job_id": job.id, "status": job.status},
        status_code=202,
        headers={"Location": f"/exports/{job.id}"},
    )


def _export(session, job_id: str, key: Principal):
    job = jobs.get_job(session, job_id, key.jobs_of)
    if job.kind != "export":
        raise NotFound(f"no export with id {job_id}", field="id")
    return job


@router.get(
    "/exports/{job_id}",
    response_model=JobRead,
    summary="An export job: status, progress, and once it has succeeded its files",
    responses=errors(*AUTH, 404),
)
def get_export(session: ReadSessionDep, key: TrainKey, job_id: str):
    job = _export(session, job_id, key)
    return jobs.to_dict(job) | progress_of.describe(session, job)


@router.get(
    "/exports/{job_id}/files/{name:path}",
    response_class=Response,
    summary="One file of a finished export, by its name in the result",
    responses={
        200: {
            "content": {
                m: {"schema": {"type": "string", "format": "binary"}} for m in MEDIA.values()
            },
            "description": "The file's bytes",
        },
        **errors(
            *AUTH,
            404,
            409,
            500,
            s404="No such export, or no file of this name in it",
            s409="The export has not succeeded (yet)",
            s500="`Blob corrupt`: not served",
        ),
    },
)
def get_export_file(
    session: ReadSessionDep,
    blobs: BlobsDep,
    key: TrainKey,
    job_id: str,
    name: Annotated[str, Path(max_length=256)],
):
    job = _export(session, job_id, key)
    if job.status != jobs.SUCCEEDED:
        raise Conflict(
            f"export {job_id} is {job.status}: its files come once it has succeeded", field="id"
        )
    entry = next((f for f in (job.result or {}).get("files", []) if f["name"] == name), None)
    if entry is None:
        raise NotFound(f"export {job_id} has no file {name!r}", field="name")
    suffix = "." + name.rsplit(".", 1)[-1]
    filename = name.replace("/", "-")
    return Response(
        blobs.get(entry["sha256"]),
        media_type=MEDIA.get(suffix, "application/octet-stream"),
        headers={
            "Content-Disposition": f'attachment; filename="{filename}"',
            "X-Content-Type-Options": "nosniff",
        },
    )
