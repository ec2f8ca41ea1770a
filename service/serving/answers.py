"""Inference as the transports call it: REST routes and their gRPC twins call these functions.
Each takes the process's ModelServer and raw image bytes, and answers plain data."""

import asyncio
import functools
import math
import time

import numpy as np

from curiosity.service import metrics
from curiosity.service.errors import InvalidInput, PayloadTooLarge, ProblemError
from curiosity.service.interactions.images import check_pixels, decode
from curiosity.service.serving.gallery import FILTERS, gone, l2_normalize
from curiosity.service.serving.model_server import ModelServer
from curiosity.service.serving.onnx_engine import answered
from curiosity.service.serving.overlay import heatmap_png, overlay_png
from curiosity.service.storage.blobs import sha256_hex


def observed(endpoint: str):
    """Count and time each call of an inference function by its endpoint and outcome (`ok`, or the
    status of the error it answered), whichever transport called it."""

    def wrap(fn):
        @functools.wraps(fn)
        async def timed(*args, **kwargs):
            start, outcome = time.perf_counter(), "ok"
            try:
                return await fn(*args, **kwargs)
            except ProblemError as e:
                outcome = str(e.status)
                raise
            except Exception:
                outcome = "500"
                raise
            finally:
                metrics.INFERENCE.labels(endpoint, outcome).observe(time.perf_counter() - start)

        return timed

    return wrap


def _fields(images: list[bytes]) -> list[str]:
    return ["image"] if len(images) == 1 else [f"image[{i}]" for i in range(len(images))]


def _check_sizes(models: ModelServer, images: list[bytes]) -> None:
    """Every image within the inference pixel limit, and all of them together within the request's,
    from their headers, before any is decoded."""
    settings = models.settings
    total = sum(
        check_pixels(data, field, settings.max_inference_pixels)
        for data, field in zip(images, _fields(images))
    )
    if total > settings.max_request_pixels:
        raise PayloadTooLarge(
            f"images: {len(images)} images of {total} pixels together, over the limit of "
            f"{settings.max_request_pixels} pixels a request: send them in several requests",
            field="images",
        )


def _decode_all(engine, images: list[bytes]) -> np.ndarray:
    return np.stack(
        [engine.network_input(decode(data, f)) for data, f in zip(images, _fields(images))]
    )


@observed("embed")
async def embed(models: ModelServer, images: list[bytes], *, normalize: bool = False) -> dict:
    _check_sizes(models, images)
    engine = models.require_engine()
    inputs = await asyncio.to_thread(_decode_all, engine, images)
    vectors = await models.batcher.embed(engine, inputs)
    if normalize:
        vectors = l2_normalize(vectors)
    return {
        "model_id": engine.model_id,
        "dim": engine.dim,
        "normalized": normalize,
        "embeddings": vectors.tolist(),
    }


def _filters(filters: dict | None, exclude: set[str]):
    """A row test for Gallery.search: every given filter matches and the row's interaction is not
    excluded; None when there is nothing to test."""
    wanted = {name: value for name, value in (filters or {}).items() if value not in (None, "")}
    unknown = set(wanted) - set(FILTERS)
    if unknown:
        raise InvalidInput(
            f"{sorted(unknown)[0]}: not a retrieval filter (one of {', '.join(FILTERS)})",
            field=sorted(unknown)[0],
        )
    if not wanted and not exclude:
        return None
    return lambda row: (
        row["interaction_id"] not in exclude
        and all(row.get(name) == value for name, value in wanted.items())
    )


@observed("retrieve")
async def retrieve(
    models: ModelServer,
    *,
    image: bytes | None = None,
    embedding=None,
    k: int = 10,
    max_k: int = 100,
    exclude_self: bool = False,
    exclude_interaction_id: str | None = None,
    min_score: float | None = None,
    filters: dict | None = None,
) -> dict:
    """The `k` stored images nearest the query (an image or an fc7 vector), best first.
    `exclude_self`: leave out the interactions that stored the query image itself;
    `exclude_interaction_id`: leave out that interaction; `filters`: object_id, kind, robot_id,
    split, category (meta) equal to these; `min_score`: no neighbour below this cosine."""
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= max_k:
        raise InvalidInput(f"k: between 1 and {max_k}", field="k")
    if min_score is not None and (
        not isinstance(min_score, (int, float))
        or isinstance(min_score, bool)
        or not -1.0 <= min_score <= 1.0
    ):
        raise InvalidInput("min_score: a cosine similarity in [-1, 1]", field="min_score")
    if exclude_self and image is None:
        raise InvalidInput(
            "exclude_self: only for an image query (give exclude_interaction_id instead)",
            field="exclude_self",
        )
    engine, gallery = (
        models.retrieval()
    )  # the query is embedded by the engine of the gallery it searches
    if embedding is not None:
        if not isinstance(embedding, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in embedding
        ):
            raise InvalidInput("embedding: a list of numbers", field="embedding")
        if len(embedding) != engine.dim:
            raise InvalidInput(
                f"embedding: {len(embedding)} numbers; model {engine.model_id} embeds in "
                f"{engine.dim}",
                field="embedding",
            )
        if not all(math.isfinite(x) for x in embedding):
            raise InvalidInput("embedding: not finite", field="embedding")
        query = np.asarray(embedding, np.float32)
    else:
        assert image is not None, "a query is an image or an embedding"
        _check_sizes(models, [image])
        inputs = await asyncio.to_thread(_decode_all, engine, [image])
        query = (await models.batcher.embed(engine, inputs))[0]
    exclude = (
        gallery.interactions_with(sha256_hex(image))
        if exclude_self and image is not None  # exclude_self is refused without an image
        else set()
    )
    if exclude_interaction_id:
        exclude.add(exclude_interaction_id)
    keep = _filters(filters, exclude)
    start = time.perf_counter()
    neighbors = await asyncio.to_thread(_search_live, models, gallery, query, k, keep, min_score)
    metrics.SEARCH_SECONDS.observe(time.perf_counter() - start)
    return {"model_id": engine.model_id, "neighbors": [_answered(n) for n in neighbors]}


def _search_live(
    models: ModelServer, gallery, query: np.ndarray, k: int, keep, min_score
) -> list[dict]:
    """The gallery's nearest rows whose records are still stored and not quarantined, checked in
    the database: rows of records deleted or quarantined since they went in are forgotten by the
    gallery and the search goes on past them (an index is never rebuilt for that)."""
    while True:
        found = gallery.search(query, k, keep=keep, min_score=min_score)
        with models.db.read() as session:
            dead = gone(session, found)
        if not dead:
            return found
        gallery.forget(dead)


def _answered(neighbor: dict) -> dict:
    return {name: value for name, value in neighbor.items() if name != "seq"}


@observed("graspmap")
async def graspmap(models: ModelServer, image: bytes, *, picture: str | None = None):
    """The grasp map of one image: its figures (a dict), or a PNG: `picture="overlay"` drawn over
    the image for a person, `"heatmap"` the best angle's map alone at the image's own pixels."""
    _check_sizes(models, [image])
    engine = models.require_engine()

    def run():
        rgb = decode(image)
        start = time.perf_counter()
        result = engine.graspmap(rgb)
        metrics.GRASPMAP_SECONDS.labels(metrics.size_bucket(rgb.shape[1], rgb.shape[0])).observe(
            time.perf_counter() - start
        )
        if picture == "overlay":
            return overlay_png(rgb, result)
        if picture == "heatmap":
            return heatmap_png(result, rgb.shape[1], rgb.shape[0])
        out = answered(
            result
        )  # flat, row-major over `shape`: the layout of gRPC's GraspMapResponse
        return {**out, "probabilities": out["probabilities"].tolist()}

    return await asyncio.to_thread(run)
