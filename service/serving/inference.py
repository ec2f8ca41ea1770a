"""Inference as the transports call it: REST routes and their gRPC twins call these functions.
Each takes the process's ModelServer and raw image bytes, and answers plain data."""

import asyncio
import math

import numpy as np

from service.errors import InvalidInput
from service.interactions.images import check_pixels, decode
from service.serving.gallery import l2_normalize
from service.serving.model_server import ModelServer
from service.serving.overlay import overlay_png


def _fields(images: list[bytes]) -> list[str]:
    return ["image"] if len(images) == 1 else [f"image[{i}]" for i in range(len(images))]


def _check_sizes(models: ModelServer, images: list[bytes]) -> None:
    """Every image within the inference pixel limit, from its header, before any is decoded."""
    for data, field in zip(images, _fields(images)):
        check_pixels(data, field, models.settings.max_inference_pixels)


def _decode_all(engine, images: list[bytes]) -> np.ndarray:
    return np.stack([engine.prepare(decode(data, f)) for data, f in zip(images, _fields(images))])


async def embed(models: ModelServer, images: list[bytes], *, normalize: bool = False) -> dict:
    _check_sizes(models, images)
    engine = models.require_engine()
    inputs = await asyncio.to_thread(_decode_all, engine, images)
    vectors = await models.batcher.embed(engine, inputs)
    if normalize:
        vectors = l2_normalize(vectors)
    return {"model_id": engine.model_id, "dim": engine.dim, "normalized": normalize, "embeddings": vectors.tolist()}


async def retrieve(models: ModelServer, *, image: bytes | None = None, embedding=None, k: int = 10, max_k: int = 100) -> dict:
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= max_k:
        raise InvalidInput(f"k: between 1 and {max_k}", field="k")
    engine = models.require_engine()
    if embedding is not None:
        if not isinstance(embedding, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in embedding):
            raise InvalidInput("embedding: a list of numbers", field="embedding")
        if len(embedding) != engine.dim:
            raise InvalidInput(f"embedding: {len(embedding)} numbers; model {engine.model_id} embeds in {engine.dim}",
                               field="embedding")
        if not all(math.isfinite(x) for x in embedding):
            raise InvalidInput("embedding: not finite", field="embedding")
        query = np.asarray(embedding, np.float32)
    else:
        _check_sizes(models, [image])
        inputs = await asyncio.to_thread(_decode_all, engine, [image])
        query = (await models.batcher.embed(engine, inputs))[0]
    gallery = models.require_gallery(engine)
    neighbors = await asyncio.to_thread(gallery.search, query, k)
    return {"model_id": engine.model_id, "neighbors": neighbors}


async def graspmap(models: ModelServer, image: bytes, *, png: bool = False):
    _check_sizes(models, [image])
    engine = models.require_engine()

    def run():
        rgb = decode(image)
        result = engine.graspmap(rgb)
        if png:
            return overlay_png(rgb, result)
        return {**result, "probabilities": np.round(result["probabilities"], 5).tolist()}

    return await asyncio.to_thread(run)
