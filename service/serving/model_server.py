"""What an API process serves: the promoted model's engine, its gallery, and an embed batcher.

Every process polls the registry, so a promotion reaches all of them without a restart; the new
engine is loaded beside the old one and swapped in by one assignment. The gallery that a worker
built for the model is loaded from the blob store and kept up to date with the records that
arrived since: first the additions any API process persisted (applied, not embedded again), then
the records none has taken in yet, embedded here in small batches and persisted for the others
(service/serving/gallery.py). While the served model's index job has failed (or was canceled),
retrieval answers from the last good index, that of the model promoted last before it that has
one, with that model's engine, and /readyz says so."""

import asyncio
import logging
import threading
import time

import numpy as np
from sqlalchemy import select

from curiosity.service import metrics
from curiosity.service.config import Settings
from curiosity.service.errors import Unavailable
from curiosity.service.jobs import lifecycle
from curiosity.service.models import registry
from curiosity.service.serving.gallery import (
    Gallery,
    chained_additions,
    embed_images,
    get_addition,
    put_addition,
    record_addition,
    settled_seq,
    stored_images,
)
from curiosity.service.serving.onnx_engine import Engine
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import TrainedModel

log = logging.getLogger("curiosity.serving")


class ModelServer:
    def __init__(self, db, blobs: BlobStore, settings: Settings):
        self.db, self.blobs, self.settings = db, blobs, settings
        self.engine: Engine | None = None
        # (engine, gallery) pairs, each swapped in by one assignment: the served model's, and the
        # last good index that answers retrieval while the served model's index job has failed
        self.index: tuple[Engine, Gallery] | None = None
        self.fallback: tuple[Engine, Gallery] | None = None
        # how the served model's last index job ended, when it failed
        self.index_failure: str | None = None
        self.status = "no model is promoted yet: POST /models/{id}/promote"
        self._lock = threading.Lock()  # one refresh at a time
        self.batcher = EmbedBatcher(settings.embed_max_batch, settings.embed_max_wait_ms / 1000)
        self._wake: asyncio.Event | None = None

    # --- what requests call ---------------------------------------------------------------------

    @property
    def gallery(self) -> Gallery | None:
        """The served model's gallery (None until its index is loaded)."""
        index = self.index
        return index[1] if index else None

    @property
    def retrieval_status(self) -> str:
        engine, index, fallback, failure = (
            self.engine,
            self.index,
            self.fallback,
            self.index_failure,
        )
        if engine is None:
            return "no model is served"
        if index is not None:
            return f"ready: {len(index[1])} images"
        if failure is None:
            return f"the index of model {engine.model_id} is being built"
        if fallback is not None:
            return (
                f"{failure}; answering from the index of model "
                f"{fallback[0].model_id} ({len(fallback[1])} images), the last promoted before it, "
                f"until promoting {engine.model_id} again builds its own"
            )
        return (
            f"{failure}, and no model promoted before it has an index to answer from: promote "
            f"{engine.model_id} again to build its own"
        )

    def require_engine(self) -> Engine:
        engine = self.engine
        if engine is None:
            raise Unavailable(self.status)
        return engine

    def retrieval(self) -> tuple[Engine, Gallery]:
        """The engine and gallery that answer retrieval: the served model's, or the last good
        index while the served model's index job has failed."""
        engine, index, fallback, failure = (
            self.engine,
            self.index,
            self.fallback,
            self.index_failure,
        )
        if index is not None:
            return index
        if engine is None:
            raise Unavailable(self.status)
        if failure is None:
            raise Unavailable(
                f"the retrieval index of model {engine.model_id} is being built; try again shortly"
            )
        if fallback is None:
            raise Unavailable(self.retrieval_status)
        return fallback

    # --- keeping up with the registry -----------------------------------------------------------

    def refresh(self) -> None:
        with self._lock:
            with self.db.read() as session:
                row = registry.promoted(session)
                if row is None:
                    return
                model_id, artifacts, gallery_ref = row.id, dict(row.artifacts), row.gallery
                failure = None if gallery_ref else index_failure(session, model_id)
                last_good = last_indexed(session, row) if failure else None
                fallback = (
                    (last_good.id, dict(last_good.artifacts), last_good.gallery)
                    if last_good
                    else None
                )
            if self.engine is None or self.engine.model_id != model_id:
                engine = Engine.of_model(
                    model_id, artifacts, self.blobs, self.settings.onnx_threads
                )
                self.index = None  # requests that hold the old engine and gallery finish on them
                self.engine = engine
                self.status = f"serving model {model_id}"
                metrics.SERVED_MODEL.info({"model_id": model_id})
                metrics.GALLERY_IMAGES.set(0)
                log.info("now serving model %s", model_id, extra={"model_id": model_id})
            if self.index is None and gallery_ref:
                self.index = (self.engine, Gallery.load(self.blobs, gallery_ref))
            self._fall_back(failure if self.index is None else None, fallback)
            for engine, gallery in filter(None, (self.index, self.fallback)):
                self._catch_up(engine, gallery)
            answering = self.index or self.fallback
            metrics.GALLERY_IMAGES.set(len(answering[1]) if answering else 0)

    def _fall_back(self, failure: str | None, fallback: tuple | None) -> None:
        """Hold the last good index (model id, artifacts, gallery ref) while the served model's
        index job has failed; let it go otherwise."""
        if failure is None:
            self.index_failure, self.fallback = None, None
            return
        if fallback is None:
            self.fallback = None
        elif self.fallback is None or self.fallback[0].model_id != fallback[0]:
            model_id, artifacts, ref = fallback
            engine = Engine.of_model(model_id, artifacts, self.blobs, self.settings.onnx_threads)
            self.fallback = (engine, Gallery.load(self.blobs, ref))
        if failure != self.index_failure:
            assert self.engine is not None  # refresh() serves one before it falls back
            log.warning(
                "%s; retrieval answers from %s",
                failure,
                f"model {fallback[0]}'s index" if fallback else "no index (503)",
                extra={"model_id": self.engine.model_id},
            )
        self.index_failure = failure

    def _catch_up(self, engine: Engine, gallery: Gallery, limit: int = 256) -> None:
        """Apply the additions persisted since the gallery was last extended, then embed the images
        of records that arrived after them and persist those as the next addition."""
        with self.db.read() as session:
            chain = chained_additions(session, engine.model_id, gallery.last_seq)
        for addition in chain:
            vectors, added = get_addition(self.blobs, addition)
            gallery.add(vectors, added, addition.last_seq)
            metrics.GALLERY_ADDED.labels("persisted").inc(len(added))
        after = gallery.last_seq
        with self.db.read() as session:
            horizon = settled_seq(session, settle_s=self.settings.gallery_settle_s, after_seq=after)
            rows = (
                stored_images(session, after_seq=after, up_to_seq=horizon, limit=limit)
                if horizon > after
                else []
            )
        if not rows:
            return
        if len(rows) == limit:  # whole records only, unless one fills the batch
            rows = [r for r in rows if r.seq < rows[-1].seq] or rows
        # one ONNX Runtime call; a record whose image cannot be read is left out, and the addition
        # still ends past it (even holding nothing), so that no process tries it again
        vectors, gallery_rows, skipped = embed_images(engine, self.blobs, rows, batch=len(rows))
        keys = put_addition(self.blobs, vectors, gallery_rows)
        with self.db.session() as session:
            linked = record_addition(
                session, engine.model_id, after_seq=after, last_seq=rows[-1].seq, keys=keys
            )
        if linked:
            gallery.add(vectors, gallery_rows, rows[-1].seq)
            metrics.GALLERY_ADDED.labels("embedded").inc(len(gallery_rows))
            metrics.count_unreadable_in_gallery(len(skipped))
            for note in skipped:
                log.warning(
                    "gallery: record %s (%s) left out: %s",
                    note["id"],
                    note["kind"],
                    note["reason"],
                    extra={"model_id": engine.model_id},
                )
        else:  # another process took in the same records first: its addition is applied next time
            log.info(
                "gallery addition after seq %d was linked by another process",
                after,
                extra={"model_id": engine.model_id},
            )

    def wake(self) -> None:
        """Refresh now rather than at the next poll (this process just promoted a model)."""
        if self._wake is not None:
            self._wake.set()

    async def run(self) -> None:
        """Poll the registry and extend the gallery, forever."""
        self._wake = asyncio.Event()
        while True:
            try:
                await asyncio.to_thread(self.refresh)
            except Exception:
                log.exception("model refresh failed; trying again")
            try:
                await asyncio.wait_for(self._wake.wait(), self.settings.model_refresh_s)
            except TimeoutError:
                pass
            self._wake.clear()


def last_indexed(session, served: TrainedModel) -> TrainedModel | None:
    """The model promoted last before `served` that has a retrieval index: what retrieval answers
    from while `served` has none because its index job failed."""
    earlier = session.scalars(
        select(TrainedModel)
        .where(TrainedModel.promoted_at < served.promoted_at)
        .order_by(TrainedModel.promoted_at.desc())
    )
    return next((model for model in earlier if model.gallery), None)


def index_failure(session, model_id: str) -> str | None:
    """How the model's last index job ended, when it failed or was canceled (None otherwise)."""
    job = lifecycle.latest_for_model(session, "index", model_id)
    if job is None or job.status not in (lifecycle.FAILED, lifecycle.CANCELED):
        return None
    ended = f"failed ({job.error})" if job.status == lifecycle.FAILED else "was canceled"
    return f"the index job {job.id} of model {model_id} {ended}"


class EmbedBatcher:
    """Concurrent /embed requests share one ONNX Runtime call. A batch takes every request
    already waiting (those that came while the previous call ran), up to `max_batch` images, and
    then waits at most `max_wait_s` for more: 0 (the default) runs at once, so a lone client never
    waits, while under load batches still form from the requests queued behind each call."""

    def __init__(self, max_batch: int, max_wait_s: float):
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None

    async def embed(self, engine: Engine, inputs: np.ndarray) -> np.ndarray:
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._task = asyncio.create_task(self._run())
        future = asyncio.get_running_loop().create_future()
        await self._queue.put((engine, inputs, future))
        return await future

    async def _next(self, remaining: float):
        """The next queued request: at once if one waits, else within
        `remaining` s; None if none."""
        queue = self._queue
        assert queue is not None  # embed() made it before it started _run
        if not queue.empty():
            return queue.get_nowait()
        if remaining <= 0:
            return None
        try:
            return await asyncio.wait_for(queue.get(), remaining)
        except TimeoutError:
            return None

    async def _run(self) -> None:
        queue = self._queue
        assert queue is not None  # embed() made it before it started this
        held = None
        while True:
            first = held or await queue.get()
            held = None
            engine, batch, n = first[0], [first], len(first[1])
            deadline = time.monotonic() + self.max_wait_s
            while n < self.max_batch:
                item = await self._next(deadline - time.monotonic())
                if item is None:
                    break
                if item[0] is not engine:  # another model: it starts the next batch
                    held = item
                    break
                batch.append(item)
                n += len(item[1])
            metrics.EMBED_BATCH.observe(n)
            try:
                out = await asyncio.to_thread(
                    engine.embed_inputs, np.concatenate([b[1] for b in batch])
                )
            except Exception as e:
                for *_, future in batch:
                    if not future.done():
                        future.set_exception(e)
                continue
            start = 0
            for _, inputs, future in batch:
                if not future.done():
                    future.set_result(out[start : start + len(inputs)])
                start += len(inputs)
