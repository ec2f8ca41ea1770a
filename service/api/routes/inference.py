"""/embed, /retrieve and /graspmap: the promoted model, over REST (gRPC twins in service/rpc)."""

from typing import Annotated

import orjson

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from starlette.datastructures import UploadFile

from service.serving import inference
from service.api.deps import SettingsDep, require
from service.errors import InvalidInput, UnsupportedMediaType

router = APIRouter(tags=["inference"])


def json_response(content: dict) -> Response:
    """With orjson: an fc7 vector of 2,048 floats takes 0.04 ms instead of json's 1.2 ms (a grasp
    map's ~15K floats took FastAPI's own encoder 66 ms that blocked every other request)."""
    return Response(orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")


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


@router.post("/embed", dependencies=[require("infer")], summary="Images -> fc7 embeddings of the promoted model")
async def post_embed(request: Request, settings: SettingsDep, normalize: bool = False):
    images = await read_images(request, settings.embed_max_images)
    return json_response(await inference.embed(request.app.state.models, images, normalize=normalize))


@router.post("/retrieve", dependencies=[require("infer")],
             summary="An image part, or JSON {\"embedding\": [...], \"k\": n} -> the nearest stored images")
async def post_retrieve(request: Request, settings: SettingsDep, k: Annotated[int | None, Query()] = None):
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("application/json"):
        from service.interactions.schema import loads_strict

        body = loads_strict(await request.body(), "body")
        if not isinstance(body, dict) or "embedding" not in body:
            raise InvalidInput("embedding: a JSON body needs {\"embedding\": [...]}", field="embedding")
        k = body.get("k", k)
        query = {"embedding": body["embedding"]}
    else:
        (image,) = await read_images(request, 1)
        query = {"image": image}
    result = await inference.retrieve(request.app.state.models, **query, k=10 if k is None else k, max_k=settings.max_k)
    return json_response(result)


@router.post("/graspmap", dependencies=[require("infer")],
             summary="An image -> the 18-angle graspability map and the best grasp; ?format=png for an overlay")
async def post_graspmap(request: Request, format: Annotated[str, Query(pattern="^(json|png)$")] = "json"):
    (image,) = await read_images(request, 1)
    result = await inference.graspmap(request.app.state.models, image, png=format == "png")
    if format == "png":
        return Response(result, media_type="image/png")
    return json_response(result)
