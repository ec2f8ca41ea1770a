"""/embed, /retrieve and /graspmap: the promoted model, over REST (gRPC twins in service/rpc)."""

from typing import Annotated

import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from starlette.datastructures import UploadFile

from curiosity.service.api.deps import SettingsDep, require
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import EmbedAnswer, GraspMapAnswer, RetrieveAnswer, RetrieveQuery
from curiosity.service.errors import InvalidInput, UnsupportedMediaType
from curiosity.service.serving import answers

router = APIRouter(tags=["inference"])


def json_response(content: dict) -> Response:
    """With orjson: an fc7 vector of 2,048 floats takes 0.04 ms instead of json's 1.2 ms (a grasp
    map's ~15K floats took FastAPI's own encoder 66 ms that blocked every other request)."""
    return Response(
        orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json"
    )


async def read_images(request: Request, most: int) -> list[bytes]:
    """The `image` parts of a multipart body, in order."""
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise UnsupportedMediaType("send multipart/form-data with one or more 'image' parts")
    form = await request.form(max_files=most, max_fields=4)
    try:
        images = []
        for name, value in form.multi_items():
            if name != "image" or not isinstance(value, UploadFile):
                raise InvalidInput(f"{name}: unexpected part (send 'image' file parts)", field=name)
            images.append(await value.read())
        if not images:
            raise InvalidInput("image: at least one 'image' part is required", field="image")
        return images
    finally:
        await form.close()


def _images_body(many: bool, also_json: bool = False) -> dict:
    one = {"type": "string", "format": "binary", "description": "PNG or JPEG"}
    image = (
        {"type": "array", "items": one, "description": "One or more images, in order"}
        if many
        else one
    )
    content = {
        "multipart/form-data": {
            "schema": {"type": "object", "required": ["image"], "properties": {"image": image}}
        }
    }
    if also_json:
        content["application/json"] = {"schema": {"$ref": "#/components/schemas/RetrieveQuery"}}
    return {"requestBody": {"required": True, "content": content}}


NOT_SERVED = "No model is promoted yet, or (retrieve) its index is being built"


@router.post(
    "/embed",
    dependencies=[require("infer")],
    response_model=EmbedAnswer,
    summary="Images -> fc7 embeddings of the promoted model",
    description="One vector per `image` part, in order; `normalize=true` scales each to unit "
    "length. Concurrent requests share ONNX Runtime calls.",
    openapi_extra=_images_body(many=True),
    responses=errors(*AUTH, 413, 415, 422, 503, s503=NOT_SERVED),
)
async def post_embed(request: Request, settings: SettingsDep, normalize: bool = False):
    images = await read_images(request, settings.embed_max_images)
    return json_response(await answers.embed(request.app.state.models, images, normalize=normalize))


@router.post(
    "/retrieve",
    dependencies=[require("infer")],
    response_model=RetrieveAnswer,
    summary="An image or an fc7 vector -> the nearest stored images",
    description="Send one `image` part (multipart; options as query parameters), or JSON "
    '`{"embedding": [...], "k": n, ...}` with the same options as fields. Filters keep '
    "neighbours whose record has that object_id, kind, robot_id, or meta split / category; "
    "`exclude_self` leaves out the records that stored the query image itself; `min_score` "
    "drops neighbours below that cosine similarity (fewer than k may come back).",
    openapi_extra=_images_body(many=False, also_json=True),
    responses=errors(*AUTH, 413, 415, 422, 503, s503=NOT_SERVED),
)
async def post_retrieve(
    request: Request,
    settings: SettingsDep,
    k: Annotated[int | None, Query(description="How many neighbours (default 10)")] = None,
    exclude_self: Annotated[
        bool, Query(description="Leave out the records that stored this very image")
    ] = False,
    exclude_interaction_id: Annotated[
        str | None, Query(description="Leave out this record's images")
    ] = None,
    min_score: Annotated[
        float | None, Query(description="Lowest cosine similarity answered", ge=-1, le=1)
    ] = None,
    object_id: str | None = None,
    kind: str | None = None,
    robot_id: str | None = None,
    split: Annotated[str | None, Query(description="meta.split of the neighbour's record")] = None,
    category: Annotated[
        str | None, Query(description="meta.category of the neighbour's record")
    ] = None,
):
    options = {
        "exclude_self": exclude_self,
        "exclude_interaction_id": exclude_interaction_id,
        "min_score": min_score,
    }
    filters = {
        "object_id": object_id,
        "kind": kind,
        "robot_id": robot_id,
        "split": split,
        "category": category,
    }
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("application/json"):
        from curiosity.service.interactions.schema import loads_strict

        body = loads_strict(await request.body(), "body")
        if not isinstance(body, dict) or "embedding" not in body:
            raise InvalidInput(
                'embedding: a JSON body needs {"embedding": [...]}', field="embedding"
            )
        unknown = set(body) - set(RetrieveQuery.model_fields)
        if unknown:
            name = sorted(unknown)[0]
            raise InvalidInput(
                f"{name}: unknown field (known: {', '.join(RetrieveQuery.model_fields)})",
                field=name,
            )
        k = body.get("k", k)
        options |= {
            name: body[name] for name in ("exclude_interaction_id", "min_score") if name in body
        }
        filters |= {name: body[name] for name in filters if name in body}
        query = {"embedding": body["embedding"]}
    else:
        (image,) = await read_images(request, 1)
        query = {"image": image}
    result = await answers.retrieve(
        request.app.state.models,
        **query,
        k=10 if k is None else k,
        max_k=settings.max_k,
        filters=filters,
        **options,
    )
    return json_response(result)


@router.post(
    "/graspmap",
    dependencies=[require("infer")],
    response_model=GraspMapAnswer,
    summary="An image -> its 18-angle graspability map and the best grasps",
    description="`probabilities` is flat, row-major over `shape` [angles, rows, cols] (as on "
    "gRPC); cell (i, j) is the pixel (offset + stride * j, offset + stride * i). `format=png`: the "
    "best angle's map drawn over the image, with the best grasp, a colour bar (0 to 1) and the "
    "margin the map does not cover hatched; small images are drawn at an integer multiple of "
    "their size. `format=heatmap`: the best angle's map alone as an RGBA PNG of the image's own "
    "size, pixel for pixel, transparent where the map does not reach: to lay over the image.",
    openapi_extra=_images_body(many=False),
    responses={
        200: {
            "content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
            "description": (
                "The map (JSON), the overlay (format=png) or the aligned heatmap (format=heatmap)"
            ),
        },
        **errors(*AUTH, 413, 415, 422, 503, s503=NOT_SERVED),
    },
)
async def post_graspmap(
    request: Request, format: Annotated[str, Query(pattern="^(json|png|heatmap)$")] = "json"
):
    (image,) = await read_images(request, 1)
    picture = {"png": "overlay", "heatmap": "heatmap"}.get(format)
    result = await answers.graspmap(request.app.state.models, image, picture=picture)
    if picture is not None:
        return Response(result, media_type="image/png")
    return json_response(result)
