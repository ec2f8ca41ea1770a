"""POST and GET /interactions, GET /blobs/{sha256}, GET /stats."""

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import UploadFile

from curiosity.service.api.deps import (
    BlobsDep,
    ReadSessionDep,
    SessionDep,
    SettingsDep,
    StoreDep,
    require,
)
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import (
    DeletedRead,
    IngestAnswer,
    InteractionPage,
    InteractionRead,
    QuarantineRead,
    Stats,
)
from curiosity.service.errors import InvalidInput, UnsupportedMediaType
from curiosity.service.interactions import curation, queries
from curiosity.service.interactions import ingest as ingest_domain
from curiosity.service.interactions.ingest import ImagePart, Submission

router = APIRouter(tags=["interactions"])

INGEST_EXAMPLE = (
    "a part `record` (JSON: the schema RecordIn of GET /openapi.json) and the image parts it "
    "names: `image` (grasp, poke), `image_before` and `image_after` (push), `view` two or more "
    "times (views)."
)


async def read_submission(request: Request, max_images: int) -> Submission:
    """The multipart body as a submission: the record part as sent (a store process parses it),
    image parts read."""
    content_type = request.headers.get("content-type", "")
    if not content_type.startswith("multipart/form-data"):
        raise UnsupportedMediaType(
            "POST /interactions takes multipart/form-data with " + INGEST_EXAMPLE
        )
    form = await request.form(max_files=max_images + 1, max_fields=4, max_part_size=1024 * 1024)
    try:
        raw = None
        images: list[ImagePart] = []
        for name, value in form.multi_items():
            if name == "record":
                if raw is not None:
                    raise InvalidInput(
                        "record: exactly one 'record' part is required", field="record"
                    )
                raw = await value.read() if isinstance(value, UploadFile) else value
            elif isinstance(value, UploadFile):
                images.append(ImagePart(role=name, data=await value.read()))
            else:
                raise InvalidInput(
                    f"{name}: unexpected form field (images are file parts)", field=name
                )
        if raw is None:
            raise InvalidInput("record: the 'record' part is missing", field="record")
        return Submission(record=None, record_json=raw, images=images)
    finally:
        await form.close()


def _file(description: str, many: bool = False) -> dict:
    one = {"type": "string", "format": "binary", "description": description}
    return {"type": "array", "items": one, "description": description} if many else one


# the body is read part by part (route above), so its schema is given here for /docs to send files
INGEST_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["record"],
                    "properties": {
                        "record": {
                            "type": "string",
                            "description": "The record as JSON (its schema: RecordIn), e.g. "
                            '{"id": "7d0f4a4e-3c1e-4a6b-9a43-0c9a1f7f5b11", "kind": "grasp", '
                            '"robot_id": "arm-1", "object_id": "obj-042", "captured_at": '
                            '"2026-12-12T10:00:00Z", "meta": {}, "grasp": {"u": 112, "v": 112, '
                            '"theta_deg": 30.0, "success": true}}',
                        },
                        "image": _file("grasp, poke: the image (PNG or JPEG)"),
                        "image_before": _file("push: before"),
                        "image_after": _file("push: after"),
                        "view": _file("views: two or more", many=True),
                    },
                },
                "encoding": {"record": {"contentType": "application/json"}},
            }
        },
    }
}


@router.post(
    "/interactions",
    status_code=201,
    dependencies=[require("ingest")],
    response_model=IngestAnswer,
    summary="Store one interaction record with its images",
    description="multipart/form-data: "
    + INGEST_EXAMPLE
    + " 201 for a new record, 200 for an exact replay, 409 for the same id with other content.",
    openapi_extra=INGEST_BODY,
    responses={
        200: {
            "model": IngestAnswer,
            "description": "An exact replay of a stored record: nothing written",
        },
        **errors(
            *AUTH,
            409,
            413,
            415,
            422,
            503,
            s409="The same id with other content",
            s503="A store process died holding this record: send it again",
        ),
    },
)
async def post_interaction(request: Request, store: StoreDep, settings: SettingsDep):
    submission = await read_submission(request, settings.max_images_per_record)
    outcome = await store.submit(submission)  # checked and stored in a store process
    if outcome.error is not None:  # invalid (4xx naming the field) or a conflict (409)
        raise outcome.error
    status = 201 if outcome.status == ingest_domain.CREATED else 200
    return JSONResponse({"id": outcome.id, "status": outcome.status}, status_code=status)


@router.get(
    "/interactions",
    dependencies=[require("ingest")],
    response_model=InteractionPage,
    response_model_exclude_unset=True,
    summary="List records: filter by kind, robot, object, time; cursor pages",
    responses=errors(*AUTH, 422),
)
def get_interactions(
    session: ReadSessionDep,
    settings: SettingsDep,
    kind: str | None = None,
    robot_id: str | None = None,
    object_id: str | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1)] = 100,
):
    if limit > settings.max_page_size:
        raise InvalidInput(f"limit: at most {settings.max_page_size}", field="limit")
    return queries.list_interactions(
        session,
        kind=kind,
        robot_id=robot_id,
        object_id=object_id,
        since=since,
        until=until,
        cursor=cursor,
        limit=limit,
    )


@router.get(
    "/interactions/{interaction_id}",
    dependencies=[require("ingest")],
    response_model=InteractionRead,
    response_model_exclude_unset=True,
    summary="One record with its derived fields and image links",
    responses=errors(*AUTH, 404),
)
def get_interaction(session: ReadSessionDep, interaction_id: str):
    return queries.get_interaction(session, interaction_id)


class QuarantineIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str = Field("", max_length=256)


@router.post(
    "/interactions/{interaction_id}/quarantine",
    dependencies=[require("admin")],
    response_model=QuarantineRead,
    summary="Keep a record out of every later training snapshot (admin)",
    responses=errors(*AUTH, 404, 422),
)
def post_quarantine(session: SessionDep, interaction_id: str, body: QuarantineIn | None = None):
    return curation.quarantine(session, interaction_id, reason=(body or QuarantineIn()).reason)


@router.delete(
    "/interactions/{interaction_id}",
    dependencies=[require("admin")],
    response_model=DeletedRead,
    summary=(
        "Remove a record and its image links (admin); `curiosity blobs sweep` then "
        "removes its images"
    ),
    responses=errors(*AUTH, 404, 422),
)
def delete_interaction(session: SessionDep, interaction_id: str):
    return curation.delete_record(session, interaction_id)


@router.get(
    "/blobs/{sha256}",
    dependencies=[require("ingest")],
    response_class=Response,
    summary="A stored image, by its sha256",
    responses={
        200: {
            "content": {
                "image/png": {"schema": {"type": "string", "format": "binary"}},
                "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            },
            "description": "The image as it was sent",
        },
        **errors(
            *AUTH,
            404,
            500,
            s404="No image with this sha256 was stored, or its bytes are gone (`Blob missing`)",
            s500="`Blob corrupt`: the stored bytes do not have this sha256, so they are not served",
        ),
    },
)
def get_blob(session: ReadSessionDep, blobs: BlobsDep, sha256: str):
    # checked against its name as it is read (curiosity.service.storage.blobs): never corrupt
    # bytes cached as immutable
    data, content_type = queries.read_blob(
        session, blobs, sha256
    )  # the type found when it was ingested
    return Response(
        data,
        media_type=content_type,
        headers={
            "Cache-Control": "public, max-age=31536000, immutable",
            "X-Content-Type-Options": "nosniff",
        },
    )


@router.get(
    "/stats",
    dependencies=[require("ingest")],
    response_model=Stats,
    summary="Counts of records per kind, robot and object",
    responses=errors(*AUTH, 422),
)
def get_stats(
    session: ReadSessionDep,
    top: Annotated[
        int, Query(ge=1, le=10_000, description="Robots and objects listed, most records first")
    ] = 50,
):
    return queries.stats(session, top)
