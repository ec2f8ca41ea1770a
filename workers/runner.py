"""Running one job: claim it, keep its lease, train (resuming from its checkpoint), evaluate,
export, and record the model. Every write goes through service.jobs.lifecycle, so the job row always says
where the job stands."""

import json
import logging
from functools import lru_cache
import os
import socket
import threading
import time
import traceback
import uuid

from service import registry
from service.jobs import lifecycle as jobs
from service.jobs import studies
from service.storage.blobs import BlobStore, make_blob_store, sha256_hex
from service.config import get_settings
from service.storage.db import Database
from service.storage.tables import TrainedModel
from service.jobs.presets import make_config

log = logging.getLogger("curiosity.worker")


class LeaseLost(Exception):
    """Another worker holds the job now (this one was presumed dead): stop without writing."""


class Lease:
    """Heartbeats in a thread; the training loop reads `cancelled` and `lost` (cheap, no I/O)."""

    def __init__(self, db: Database, job_id: str, worker: str, interval_s: float):
        self.db, self.job_id, self.worker, self.interval_s = db, job_id, worker, interval_s
        self.cancelled = self.lost = False
        self.pending: dict = {}  # fields for the next heartbeat (progress, losses, checkpoint)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id[:8]}", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        if not self.lost:
            self.beat()

    def update(self, **fields) -> None:
        with self._lock:
            self.pending.update(fields)

    def beat(self) -> None:
        with self._lock:
            fields, self.pending = self.pending, {}
        with self.db.session() as session:
            job = jobs.heartbeat(session, self.job_id, self.worker, **fields)
        if job is None:
            self.lost = True
        else:
            self.cancelled = job.cancel_requested

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception:  # a missed beat is retried at the next interval
                log.exception("heartbeat failed for job %s", self.job_id)
            if self.lost:
                return


@lru_cache
def _parts() -> tuple[Database, BlobStore]:
    """One database engine and blob store per worker process (migrations run once, at the first job)."""
    settings = get_settings()
    return Database(settings), make_blob_store(settings)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


def run_job(job_id: str) -> str:
    """Run the job if it is queued; what became of it. A second delivery of a job that another
    worker holds (or that has ended) does nothing."""
    settings = get_settings()
    db, blobs = _parts()
    worker = _worker_name()
    with db.session() as session:
        if not jobs.claim(session, job_id, worker):
            log.info("job %s is not queued: nothing to do", job_id)
            return "skipped"
        job = jobs.get_job(session, job_id)
        kind, config, checkpoint = job.kind, dict(job.config), job.checkpoint
    with Lease(db, job_id, worker, settings.job_heartbeat_s) as lease:
        try:
            if kind == "train":
                model_id = _train(db, blobs, lease, job_id, config, checkpoint)
            else:
                model_id = {"evaluate": _evaluate, "index": _index, "analysis": _analysis}[kind](
                    db, blobs, lease, job_id, config)
            status, error = jobs.SUCCEEDED, None
        except LeaseLost:
            return "lost"
        except Exception as e:
            from workers.train import TrainingCancelled

            if isinstance(e, TrainingCancelled):
                status, error, model_id = jobs.CANCELED, None, None
            else:
                log.exception("job %s failed", job_id)
                status, error, model_id = jobs.FAILED, f"{type(e).__name__}: {e}", None
                with db.session() as session:
                    jobs.add_event(session, job_id, "log", {"traceback": traceback.format_exc()[-4000:]})
    if lease.lost:
        return "lost"
    with db.session() as session:
        jobs.finish(session, job_id, worker, status, model_id=model_id, error=error)
        if config.get("study_id"):  # the last job of a study to end writes its table
            studies.compile_if_complete(session, config["study_id"])
    return status


def _train(db: Database, blobs: BlobStore, lease: Lease, job_id: str, config: dict, checkpoint: str | None) -> str:
    from workers.dataset import load_training_data
    from workers.train import train

    cfg = make_config(config.get("preset", "cpu"), tasks=config.get("tasks"), stage1_iters=config.get("stage1_iters"),
                      stage2_cycles=config.get("stage2_cycles"), batch_size=config.get("batch_size"),
                      seed=config.get("seed"), checkpoint_every=config.get("checkpoint_every"))
    with db.session() as session:
        snapshot = jobs.take_snapshot(session, job_id)
        data, validation = load_training_data(session, blobs, job_id, cfg)
        jobs.add_event(session, job_id, "log", {"message": "dataset loaded", "counts": data.counts(),
                                                "snapshot": snapshot.get("counts", {})})
    resume = blobs.get(checkpoint) if checkpoint else None
    if resume is not None:
        with db.session() as session:
            jobs.add_event(session, job_id, "log", {"message": "resuming from the last checkpoint", "checkpoint": checkpoint})
    last_event = [0.0]

    def on_progress(info: dict) -> None:
        if lease.lost:
            raise LeaseLost()
        lease.update(progress=info["progress"] * (0.9 if config.get("evaluate", True) else 1.0), losses=info["losses"])
        now = time.monotonic()
        if now - last_event[0] >= 0.5:  # a point of the live loss curves, at most twice a second
            last_event[0] = now
            with db.session() as session:
                point = {k: info[k] for k in ("stage", "step", "steps", "progress", "losses")}
                jobs.add_event(session, job_id, "progress", point)

    def on_checkpoint(blob: bytes, info: dict) -> None:
        key = sha256_hex(blob)
        blobs.put(key, blob)
        lease.update(checkpoint=key)
        lease.beat()  # the checkpoint is the job's from now on, even if the worker dies next

    result = train(data, cfg, on_progress=on_progress, should_cancel=lambda: lease.cancelled or lease.lost,
                   on_checkpoint=on_checkpoint, resume=resume)
    if lease.lost:
        raise LeaseLost()
    return _record_model(db, blobs, lease, job_id, config, cfg, result, validation)


def _record_model(db, blobs, lease, job_id, config, cfg, result, validation) -> str:
    from workers.dataset import load_eval_data
    from workers.evaluate import evaluate_baselines, evaluate_model, head_metrics
    from workers.export import export_models

    # one model per job, whatever happens: a job resumed after its model was stored finds it
    model_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"curiosity:job:{job_id}"))
    with db.session() as session:
        if session.get(TrainedModel, model_id) is not None:
            return model_id
    metrics: dict = {"skipped_tasks": result.skipped}
    if config.get("evaluate", True):
        with db.session() as session:
            ev = load_eval_data(session, blobs, cfg)
        if ev is not None:
            metrics["ours"] = evaluate_model(result.model, ev, result.stats)
            metrics.update(evaluate_baselines(cfg, ev))
        if validation.counts()["grasp"] or validation.counts()["push"] or validation.counts()["poke"]:
            metrics["validation_heads"] = head_metrics(result.model, validation, result.stats)
        lease.update(progress=0.95)
    files, verification = export_models(result.model, cfg, {"model_id": model_id, "job_id": job_id})
    artifacts = {}
    for name, blob in files.items():
        key = sha256_hex(blob)
        blobs.put(key, blob)
        artifacts[name] = key
    checkpoint_key = sha256_hex(result.checkpoint)
    blobs.put(checkpoint_key, result.checkpoint)
    with db.session() as session:
        session.add(TrainedModel(
            id=model_id, job_id=job_id, name=config.get("name", ""), preset=cfg["preset"], config=cfg,
            stats=_jsonable(result.stats), metrics=_jsonable(metrics), checkpoint=checkpoint_key,
            artifacts=artifacts, verification=_jsonable(verification),
        ))
        session.commit()
    return model_id


def _evaluate(db, blobs, lease, job_id: str, config: dict) -> str:
    from workers.dataset import load_eval_data
    from workers.evaluate import evaluate_baselines, evaluate_model
    from workers.train import load_model

    with db.session() as session:
        model_row = registry.get_model(session, config["model_id"])
        model, cfg, stats = load_model(blobs.get(model_row.checkpoint))
        ev = load_eval_data(session, blobs, cfg)
        if ev is None:
            raise ValueError("no held-out objects to evaluate on: send views with meta.split = 'eval'")
        metrics = {**model_row.metrics, "ours": evaluate_model(model, ev, stats), **evaluate_baselines(cfg, ev)}
        model_row.metrics = _jsonable(metrics)
        session.commit()
        return model_row.id


def _index(db, blobs, lease, job_id: str, config: dict) -> str:
    """The model's retrieval gallery: every stored image embedded with the model's own embed.onnx
    (the very code that serves it), indexed, and persisted with the model."""
    import numpy as np
    from sqlalchemy import func, select

    from service.gallery import Gallery, build_index, normalise
    from service.inference import Engine, decode_rgb
    from service.storage.tables import Interaction, InteractionImage

    settings = get_settings()
    with db.session() as session:
        model = registry.get_model(session, config["model_id"])
        engine = Engine.from_bytes(model.id, blobs.get(model.artifacts["embed.onnx"]),
                                   blobs.get(model.artifacts["grasp.onnx"]))
        last_seq = session.scalar(select(func.max(Interaction.seq))) or 0
        rows = session.execute(
            select(Interaction.id, Interaction.object_id, InteractionImage.sha256)
            .join(InteractionImage, InteractionImage.interaction_seq == Interaction.seq)
            .where(Interaction.seq <= last_seq).order_by(Interaction.seq, InteractionImage.position)
        ).all()
    vectors = np.zeros((len(rows), engine.dim), np.float32)
    for start in range(0, len(rows), 64):
        chunk = rows[start : start + 64]
        inputs = np.stack([engine.prepare(decode_rgb(blobs.get(r.sha256))) for r in chunk])
        vectors[start : start + len(chunk)] = engine.embed_inputs(inputs)
        lease.update(progress=0.9 * (start + len(chunk)) / len(rows))
        if lease.cancelled or lease.lost:
            raise LeaseLost() if lease.lost else _cancelled()
    index = build_index(normalise(vectors), ann_threshold=settings.ann_threshold, nprobe=settings.ann_nprobe,
                        recall=settings.ann_recall)
    gallery = Gallery(index,
                      [{"interaction_id": r.id, "object_id": r.object_id, "sha256": r.sha256} for r in rows], last_seq)
    ref = gallery.save(blobs)
    with db.session() as session:
        registry.get_model(session, config["model_id"]).gallery = ref
        session.commit()
    return config["model_id"]


def _cancelled():
    from workers.train import TrainingCancelled

    return TrainingCancelled(0, 0)


def _analysis(db, blobs, lease, job_id: str, config: dict) -> str:
    from workers.analysis import analyse

    with db.session() as session:
        model = registry.get_model(session, config["model_id"])
        result = analyse(session, blobs, model, progress=lambda p: lease.update(progress=p))
        model.analysis = _jsonable(result)
        session.commit()
    return config["model_id"]


def _jsonable(value):
    """numpy scalars and arrays inside metrics -> plain JSON values."""
    import numpy as np

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o).__name__)

    return json.loads(json.dumps(value, default=default))

