"""Running one job: claim it, keep its lease, run its kind (train, evaluate, index, analysis,
export, loop), and finish it. Job rows are written through curiosity.service.jobs.lifecycle, so the
job row always says where the job stands; model rows through curiosity.service.models.registry."""

import json
import logging
import os
import socket
import time
import traceback
import uuid
from dataclasses import dataclass
from functools import lru_cache

from curiosity.service import logs
from curiosity.service.config import get_settings
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs.broker import send_job
from curiosity.service.jobs.presets import JOB_FIELDS, TrainConfig, make_config
from curiosity.service.models import registry
from curiosity.service.storage.blobs import BlobStore, make_blob_store, sha256_hex
from curiosity.service.storage.db import Database
from curiosity.service.storage.faults import is_full
from curiosity.service.storage.tables import TrainedModel
from curiosity.workers.lease import Lease, LeaseLost
from curiosity.workers.ranks import join_ranks

log = logging.getLogger("curiosity.worker")


@lru_cache
def _parts() -> tuple[Database, BlobStore]:
    """One database engine and blob store per worker process (migrations run
    once, at the first job)."""
    settings = get_settings()
    return Database(settings), make_blob_store(settings)


@dataclass
class JobRun:
    """What one run of a job works with: every kind's function takes this one argument."""

    db: Database
    blobs: BlobStore
    lease: Lease
    job_id: str
    config: dict
    checkpoint: str | None  # blob key of the job's latest checkpoint (a resumed training job)
    # of a data-parallel training job (rank 0 writes checkpoints, events, the model row)
    rank: int = 0
    # stored images this run found missing or undecodable (service/interactions/stored.py)
    unreadable: int = 0
    result: dict | None = None  # what the job made other than a model (the job row's result)

    def event(self, type_: str, data: dict) -> None:
        with self.db.session() as session:
            jobs.add_event(session, self.job_id, type_, data)

    def skipped(self, notes: list[dict], what: str) -> None:
        """Name each record the job left out (id, kind, reason) in its events and the log; count
        those left out for an unreadable image in the job row (which /metrics reads)."""
        if not notes or self.rank > 0:  # events are rank 0's to write
            return
        names = "; ".join(f"{s['id']} ({s['kind']}: {s['reason']})" for s in notes[:20]) + (
            " ..." if len(notes) > 20 else ""
        )
        self.event(
            "log", {"message": f"skipped {len(notes)} {what}: {names}", "skipped": notes[:1000]}
        )
        log.warning("job %s skipped %d %s: %s", self.job_id, len(notes), what, names)
        self.unreadable += sum(1 for s in notes if "image" in s)
        self.lease.update(unreadable=self.unreadable)

    def put(self, blob: bytes) -> str:
        """Store bytes in the blob store under their hash; the key."""
        key = sha256_hex(blob)
        self.blobs.put(key, blob)
        return key


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


def run_job(job_id: str) -> str:
    """Run the job if it is queued; what became of it. A second delivery of a job that another
    worker holds (or that has ended) does nothing. Every log line meanwhile carries its job_id."""
    token = logs.job_id.set(job_id)
    try:
        return _run_job(job_id)
    finally:
        logs.job_id.reset(token)


def _run_job(job_id: str) -> str:
    settings = get_settings()
    db, blobs = _parts()
    worker = _worker_name()
    with db.session() as session:
        # the first delivery to claim a queued job is its rank 0; a data-parallel job's other
        # deliveries take its other ranks, one each
        rank = (
            0 if jobs.claim(session, job_id, worker) else jobs.claim_rank(session, job_id, worker)
        )
        if rank is None:
            log.info("job %s is not queued and has no free rank: nothing to do", job_id)
            return "skipped"
        job = jobs.get_job(session, job_id)
        kind, config, checkpoint = job.kind, dict(job.config), job.checkpoint
    with Lease(db, job_id, worker, settings.job_heartbeat_s, rank=rank) as lease:
        run = JobRun(db, blobs, lease, job_id, config, checkpoint, rank)
        try:
            model_id = RUNS[kind](run)
            status, error = jobs.SUCCEEDED, None
            lease.done = True
        except LeaseLost:
            return "lost"
        except Exception as e:
            from curiosity.workers.train import RankLost, TrainingCancelled

            if isinstance(
                e, RankLost
            ):  # another rank died: all ranks again, from the last checkpoint
                log.warning("job %s rank %s: %s", job_id, rank, e)
                if rank == 0:
                    with db.session() as session:
                        if jobs.requeue(session, job_id, worker, f"a rank was lost ({e})"):
                            send_job(
                                settings, job_id, copies=jobs.ranks(jobs.get_job(session, job_id))
                            )
                return "lost"
            if isinstance(e, TrainingCancelled):
                status, error, model_id = jobs.CANCELED, None, None
            else:
                log.exception("job %s rank %s failed", job_id, rank)
                status, error, model_id = jobs.FAILED, _failure(e), None
                run.event("log", {"traceback": traceback.format_exc()[-4000:], "rank": rank})
                if rank > 0:
                    with db.session() as session:
                        jobs.fail(session, job_id, f"rank {rank}: {error}")
    if lease.lost:
        return "lost"
    if rank > 0:  # rank 0 ends the job
        return status
    with db.session() as session:
        jobs.finish(
            session, job_id, worker, status, model_id=model_id, error=error, result=run.result
        )
        if config.get("study_id"):  # the last job of a study to end writes its table
            from curiosity.workers.study import compile_if_complete

            compile_if_complete(session, config["study_id"])
    return status


def _failure(e: Exception) -> str:
    """What a failed job's row says. A full disk by name, without its path or errno (those are in
    the log and the job's traceback event); where the database is on that disk too, this is never
    written, and the reaper re-queues the job once it can be (it resumes from
    its last checkpoint)."""
    if is_full(e):
        return (
            "storage is full: the job could not store its checkpoint or model; free space and "
            "start it again"
        )
    return f"{type(e).__name__}: {e}"


def _train(run: JobRun) -> str | None:
    """A training job, or one rank of it (rank 0 records the model; the others return None)."""
    config = run.config
    cfg = make_config(
        config.get("preset", "cpu"),
        **{name: config.get(name) for name in JOB_FIELDS},
        # the host's to choose, not the job's: N ranks on one host share its cores
        threads=get_settings().train_threads or None,
    )
    # the snapshot is one short write transaction; the dataset is read in a read transaction, so
    # that ingest (which needs the write lock on SQLite) goes on while the job loads
    snapshot: dict = {}
    if run.rank == 0:
        with run.db.session() as session:
            snapshot = jobs.take_snapshot(session, run.job_id)
    if cfg.workers > 1:  # after the snapshot: the other ranks read it once rank 0 says where it is
        join_ranks(run, cfg.workers, get_settings())
    try:
        return _train_rank(run, cfg, snapshot)
    finally:
        if cfg.workers > 1:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train_rank(run: JobRun, cfg: TrainConfig, snapshot: dict) -> str | None:
    from functools import partial

    from curiosity.workers.data.store import snapshot_order, stream_training_data
    from curiosity.workers.train import train

    config, lease, rank = run.config, run.lease, run.rank
    skipped: list[
        dict
    ] = []  # records whose derived values or images cannot train (workers/data/usable.py)
    settings = get_settings()
    log_ = run.event if rank == 0 else (lambda *a: None)  # events are rank 0's to write
    with run.db.read() as session:  # an index of the snapshot, read in pages; images come per batch
        data, validation = stream_training_data(
            session,
            run.job_id,
            cfg,
            partial(make_blob_store, settings),
            skipped,
            page=settings.loader_page,
            cache_bytes=settings.loader_cache_mb << 20,
        )
        seqs, fingerprint = snapshot_order(session, run.job_id)  # the model's provenance
    log_(
        "log",
        {
            "message": "dataset loaded",
            "counts": data.counts(),
            "snapshot": snapshot.get("counts", {}),
            "skipped": len(skipped),
            "fingerprint": fingerprint,
        },
    )
    run.skipped(skipped, "unusable records")
    resume = run.blobs.get(run.checkpoint) if run.checkpoint else None
    if resume is not None:
        log_("log", {"message": "resuming from the last checkpoint", "checkpoint": run.checkpoint})
    init_from = None
    if config.get("init_from_model"):
        with run.db.read() as session:
            source = registry.get_model(session, config["init_from_model"])
        start, init_from = fine_tune_start(run.blobs.get(source.checkpoint), cfg, data)
        init_from["model_id"] = source.id
        if resume is None:  # a resumed job goes on from its own checkpoint
            resume = start
            log_(
                "log",
                {
                    "message": f"starting from model {source.id}: {init_from['copied']} tensors "
                    f"copied, {len(init_from['fresh'])} at their init",
                    **init_from,
                },
            )
    last_event = [0.0]
    latest: dict = {}

    def on_progress(info: dict) -> None:
        if lease.lost:
            raise LeaseLost()
        if rank > 0:
            return
        latest.update(
            info["losses"]
        )  # each task's last loss (the distillation stage reports its own alone)
        lease.update(
            progress=info["progress"] * (0.9 if config.get("evaluate", True) else 1.0),
            losses=dict(latest),
        )
        now = time.monotonic()
        if now - last_event[0] >= 0.5:  # a point of the live loss curves, at most twice a second
            last_event[0] = now
            run.event(
                "progress", {k: info[k] for k in ("stage", "step", "steps", "progress", "losses")}
            )

    def on_checkpoint(blob: bytes, info: dict) -> None:
        lease.update(checkpoint=run.put(blob))
        lease.beat()  # the checkpoint is the job's from now on, even if the worker dies next

    result = train(
        data,
        cfg,
        on_progress=on_progress,
        should_cancel=lambda: lease.canceled or lease.lost,
        on_checkpoint=on_checkpoint if rank == 0 else None,
        resume=resume,
        rank=rank,
        loader_workers=settings.loader_workers,
    )
    if lease.lost:
        raise LeaseLost()
    if rank > 0:
        return None
    model_id = _record_model(run, cfg, result, validation, (fingerprint, len(seqs)), init_from)
    _track(run, model_id)
    return model_id


def _track(run: JobRun, model_id: str) -> None:
    """The job and its model as an MLflow run, when a tracking store is set (workers/tracking.py).
    The model is recorded already: a store that fails is said in the job's events, and the job
    succeeds."""
    settings = get_settings()
    if not settings.mlflow_tracking_uri:
        return
    try:
        from curiosity.workers.tracking import log_training

        run_id = log_training(
            settings.mlflow_tracking_uri,
            settings.mlflow_experiment,
            run.db,
            run.blobs,
            run.job_id,
            model_id,
            artifact_location=settings.resolved_mlflow_artifact_uri(),
        )
        run.event("log", {"message": f"logged to MLflow as run {run_id}", "mlflow_run_id": run_id})
    except Exception as e:
        log.exception("job %s: logging to MLflow failed", run.job_id)
        run.event("log", {"message": f"not logged to MLflow: {type(e).__name__}: {e}"})


def fine_tune_start(source_checkpoint: bytes, cfg: TrainConfig, data) -> tuple[bytes, dict]:
    """A training run's start from another model's weights, as a checkpoint that `train` resumes
    (stage 1, step 0, no optimiser state: fresh optimisers, as a run from the init has): this
    job's network with every tensor of the source's that has the same name and shape, the rest at
    this config's init; target statistics of this job's data. What it says of the source
    ({"weights_sha256", "copied", "fresh"}) goes to the model's provenance."""
    import torch

    from curiosity.workers.data.arrays import target_stats
    from curiosity.workers.network import build_model
    from curiosity.workers.train import load_checkpoint, load_model, make_checkpoint, weights_sha256

    source, _, _ = load_model(source_checkpoint)
    weights = load_checkpoint(source_checkpoint)["model"]
    cfg = cfg.replace(threads=cfg.threads or torch.get_num_threads())  # what train() runs with
    model = build_model(cfg)
    own = model.state_dict()
    taken = {k: v for k, v in weights.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    model.load_state_dict(taken, strict=False)
    counts = data.counts()
    skipped = [t for t in cfg.tasks if counts[t] == 0]
    blob = make_checkpoint(
        model, {}, cfg, target_stats(data, cfg.poke_target), 1, 0, skipped, [], counts
    )
    return blob, {
        "weights_sha256": weights_sha256(source),
        "copied": len(taken),
        "fresh": sorted(set(own) - set(taken)),
    }


def _source_validation(
    run: JobRun, init_from: dict, validation, model
) -> tuple[dict, dict | None] | None:
    """The fine-tuned model's source on this job's validation records: the figures a promotion
    compares the new model's with, on the same grasps, and the paired AUC difference of the two
    (workers/evaluate.against_source)."""
    from curiosity.workers.evaluate import against_source, head_metrics
    from curiosity.workers.train import load_model

    if validation is None or not validation.counts()["grasp"]:
        return None
    with run.db.read() as session:
        source = registry.get_model(session, init_from["model_id"])
    before, _, stats = load_model(run.blobs.get(source.checkpoint))
    return head_metrics(before, validation, stats), against_source(model, before, validation)


def _record_model(
    run: JobRun,
    cfg: TrainConfig,
    result,
    validation,
    dataset: tuple[str, int],
    init_from: dict | None = None,
) -> str:
    """Evaluate (unless the job said not to), export and verify, and store the model row with its
    provenance (`dataset`: the snapshot's fingerprint and number of records; `init_from`: the model
    a fine-tuning job started from, whose validation figures on this job's
    records are stored beside)."""
    from curiosity.workers import transfer
    from curiosity.workers.data.store import load_eval_data
    from curiosity.workers.evaluate import model_metrics
    from curiosity.workers.export import export_models
    from curiosity.workers.provenance import provenance
    from curiosity.workers.train import weights_sha256

    model_id = registry.model_id_for_job(run.job_id)
    with run.db.session() as session:
        if session.get(TrainedModel, model_id) is not None:
            return model_id
    source = (
        None
        if init_from is None
        else {"model_id": init_from["model_id"], "weights_sha256": init_from["weights_sha256"]}
    )
    metrics: dict = {
        "skipped_tasks": result.skipped,
        "provenance": provenance(result.config, *dataset, weights_sha256(result.model), source),
    }
    if init_from is not None:
        metrics["init_from_model"] = dict(init_from)
    if run.config.get("evaluate", True):
        skipped: list[dict] = []
        with run.db.read() as session:
            ev = load_eval_data(session, run.blobs, cfg, skipped)
        run.skipped(skipped, "held-out records from evaluation")
        metrics.update(model_metrics(result.model, cfg, result.stats, ev, validation))
        metrics["transfer"] = transfer.job_metrics(result.model, cfg, get_settings().transfer_set)
        if (
            init_from is not None
            and (before := _source_validation(run, init_from, validation, result.model)) is not None
        ):
            (
                metrics["init_from_model"]["validation_heads"],
                metrics["init_from_model"]["auc_diff"],
            ) = before
        run.lease.update(progress=0.95)
    files, verification = export_models(
        result.model, cfg, {"model_id": model_id, "job_id": run.job_id}
    )
    artifacts = {name: run.put(blob) for name, blob in files.items()}
    with run.db.session() as session:
        registry.add_model(
            session,
            id=model_id,
            job_id=run.job_id,
            name=run.config.get("name", ""),
            preset=cfg.preset,
            config=result.config.to_dict(),  # as trained: with the threads it used
            stats=jsonable(result.stats),
            metrics=jsonable(metrics),
            checkpoint=run.put(result.checkpoint),
            artifacts=artifacts,
            verification=jsonable(verification),
        )
    return model_id


def _evaluate(run: JobRun) -> str:
    from curiosity.workers import transfer
    from curiosity.workers.data.store import load_eval_data
    from curiosity.workers.evaluate import model_metrics
    from curiosity.workers.train import load_model

    skipped: list[dict] = []
    with run.db.read() as session:  # reads never hold the write lock
        model_row = registry.get_model(session, run.config["model_id"])
        model, cfg, stats = load_model(run.blobs.get(model_row.checkpoint))
        ev = load_eval_data(session, run.blobs, cfg, skipped)
    run.skipped(skipped, "held-out records from evaluation")
    if ev is None:
        raise ValueError("no held-out objects to evaluate on: send views with meta.split = 'eval'")
    metrics = {
        **model_row.metrics,
        **model_metrics(model, cfg, stats, ev),
        "transfer": transfer.job_metrics(model, cfg, get_settings().transfer_set),
    }
    with run.db.session() as session:
        registry.update_model(session, model_row.id, metrics=jsonable(metrics))
    return model_row.id


def _index(run: JobRun) -> str:
    """The model's retrieval gallery: every stored image embedded with the model's own embed.onnx
    (the very code that serves it, and that keeps it current in each API process), indexed, and
    persisted with the model. Records whose images cannot be read are left out and named."""
    from curiosity.service.serving.gallery import (
        Gallery,
        build_index,
        embed_images,
        l2_normalize,
        settled_seq,
        stored_images,
    )
    from curiosity.service.serving.onnx_engine import Engine

    settings, lease = get_settings(), run.lease
    with run.db.read() as session:
        model = registry.get_model(session, run.config["model_id"])
        engine = Engine.of_model(model.id, model.artifacts, run.blobs)
        last_seq = settled_seq(
            session, settle_s=settings.gallery_settle_s
        )  # the API processes add the rest
        rows = stored_images(session, up_to_seq=last_seq)

    def on_batch(done: int) -> None:
        lease.update(progress=0.9 * done / len(rows))
        if lease.canceled or lease.lost:
            raise LeaseLost() if lease.lost else _canceled()

    vectors, gallery_rows, skipped = embed_images(engine, run.blobs, rows, on_batch=on_batch)
    run.skipped(skipped, "records whose images cannot be read")
    index = build_index(
        l2_normalize(vectors),
        ann_threshold=settings.ann_threshold,
        nprobe=settings.ann_nprobe,
        recall=settings.ann_recall,
    )
    ref = Gallery(index, gallery_rows, last_seq).save(run.blobs)
    with run.db.session() as session:
        registry.update_model(session, run.config["model_id"], gallery=ref)
    return run.config["model_id"]


def _canceled():
    from curiosity.workers.train import TrainingCancelled

    return TrainingCancelled(0, 0)


def _analysis(run: JobRun) -> str:
    from curiosity.workers.analysis import analyse

    skipped: list[dict] = []
    with run.db.read() as session:
        model = registry.get_model(session, run.config["model_id"])
        result = analyse(
            session,
            run.blobs,
            model,
            progress=lambda p: run.lease.update(progress=p),
            skipped=skipped,
        )
    run.skipped(skipped, "records whose images cannot be read")
    with run.db.session() as session:
        registry.update_model(session, model.id, analysis=jsonable(result))
    return run.config["model_id"]


def _export(run: JobRun) -> None:
    """The selection in the format asked, each file a blob (BlobPlace); the summary, with the
    files' keys, is the job's result (GET /exports/{id}, and each file's download)."""
    from curiosity.service.exchange.export import export, total
    from curiosity.service.exchange.places import BlobPlace
    from curiosity.service.exchange.records import Selection

    cfg, lease = run.config, run.lease
    sel = Selection.from_dict(cfg["selection"])
    place = BlobPlace(run.blobs)

    def progress(done: int) -> None:
        lease.update(progress=min(0.99, done / max(1, expected)))
        if lease.canceled or lease.lost:
            raise LeaseLost() if lease.lost else _canceled()

    try:
        with run.db.read() as session:  # one read transaction: what was committed when it began
            expected = total(session, sel)
            summary = export(
                session,
                run.blobs,
                sel,
                cfg["format"],
                place,
                shard_bytes=cfg["shard_bytes"],
                license=cfg.get("license", "other"),
                on_progress=progress,
            )
    finally:
        place.close()
    run.skipped(summary["skipped"], "records whose images cannot be read")
    run.result = jsonable(summary)
    return None


# every job kind (curiosity.service.jobs.lifecycle.KINDS) and what runs it
def _loop(run: JobRun) -> None:
    from curiosity.workers.loop import run_loop

    run_loop(run)


RUNS = {
    "train": _train,
    "evaluate": _evaluate,
    "index": _index,
    "analysis": _analysis,
    "export": _export,
    "loop": _loop,
}


def jsonable(value):
    """numpy scalars and arrays inside metrics -> plain JSON values; NaN (a figure with nothing to
    measure, e.g. an object seen once) -> null, which every JSON column accepts."""
    import math

    import numpy as np

    def plain(o):
        if isinstance(o, dict):
            return {k: plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple, np.ndarray)):
            return [plain(v) for v in o]
        if isinstance(o, np.generic):
            o = o.item()
        if isinstance(o, float) and not math.isfinite(o):
            return None
        return o

    return json.loads(json.dumps(plain(value)))
