"""Training jobs in an MLflow tracking store, beside a lab's other runs
(CURIOSITY_MLFLOW_TRACKING_URI; the `tracking` extra, mlflow-skinny; off when unset).

Each training job that records a model becomes one run of the experiment
CURIOSITY_MLFLOW_EXPERIMENT: its config as params; the per-task losses as metrics over the job's
steps (its progress events, which survive a resumed job; stage 2's steps follow stage 1's); every
figure of the evaluation as a metric (recall@k, mAP, the probe, the heads' validation figures, each
comparison's difference and its interval's ends as `.low` / `.high`); the ONNX files and the model
card as artifacts; tags for the job, the model and the dataset snapshot's fingerprint. A run is
looked up by its model's tag first, so a job that runs again after recording its model logs nothing
twice. Logging is the job's last step: if the store cannot be reached the job still succeeds, and
says so in its events."""

import re
import tempfile
from pathlib import Path

from sqlalchemy import select

from curiosity.service.models.card import model_card
from curiosity.service.storage.tables import Job, JobEvent, TrainedModel

SKIP = ("per_object", "provenance", "skipped_tasks", "verdicts")  # lists per object, or not figures
BATCH = 900  # MLflow takes at most 1000 metrics and 100 params a call


def metric_name(path: list[str]) -> str:
    """A figure's path as an MLflow key (letters, digits, _ - . / space and colon)."""
    return re.sub(r"[^\w.\-/ :]", "_", ".".join(path).replace("@", "_at_"))


def figures(metrics: dict, path: list[str] | None = None) -> dict[str, float]:
    """Every number in the evaluation tables by its path; an interval [lo, hi] as two."""
    out: dict[str, float] = {}
    for key, value in metrics.items():
        here = [*(path or []), str(key)]
        if key in SKIP:
            continue
        if isinstance(value, (int, float)):  # a bool too, as 0 or 1
            out[metric_name(here)] = float(value)
        elif isinstance(value, dict):
            out |= figures(value, here)
        elif (
            isinstance(value, list)
            and len(value) == 2
            and all(isinstance(v, (int, float)) for v in value)
        ):
            out[metric_name([*here, "low"])], out[metric_name([*here, "high"])] = map(float, value)
    return out


def loss_series(events: list[dict]) -> list[tuple[str, float, int]]:
    """(metric, value, step) of each progress event's losses, steps running on across stages."""
    out, offset, starts = [], 0, {}
    for e in events:
        stage = e.get("stage")
        if stage not in starts:  # a stage's steps follow those of the stages before it
            starts[stage] = offset
            offset += int(e.get("steps") or 0)
        step = starts[stage] + int(e.get("step") or 0)
        for task, value in (e.get("losses") or {}).items():
            if isinstance(value, (int, float)):
                out.append((metric_name(["loss", str(task)]), float(value), step))
    return out


def log_training(
    tracking_uri: str,
    experiment: str,
    db,
    blobs,
    job_id: str,
    model_id: str,
    artifact_location: str | None = None,
) -> str:
    """The MLflow run of this job's model (made now, or found from an earlier call): its id. An
    experiment made here keeps its artifacts at `artifact_location` (None: the store's default)."""
    import time

    from mlflow.entities import Metric, Param
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    exp_id = (
        exp.experiment_id
        if exp is not None
        else client.create_experiment(experiment, artifact_location)
    )
    found = client.search_runs(
        [exp_id], filter_string=f"tags.`curiosity.model_id` = '{model_id}'", max_results=1
    )
    if found:
        return found[0].info.run_id
    with db.read() as session:
        job, model = session.get(Job, job_id), session.get(TrainedModel, model_id)
        events = [
            e.data
            for e in session.scalars(
                select(JobEvent)
                .where(JobEvent.job_id == job_id, JobEvent.type == "progress")
                .order_by(JobEvent.seq)
            )
        ]
        card = model_card(model, job)
        config, metrics, artifacts, name = (
            dict(model.config or {}),
            dict(model.metrics or {}),
            dict(model.artifacts),
            model.name,
        )
        fingerprint = (metrics.get("provenance") or {}).get("dataset_fingerprint", "")
    tags = {
        "curiosity.job_id": job_id,
        "curiosity.model_id": model_id,
        "curiosity.dataset_fingerprint": fingerprint,
        "curiosity.preset": str(config.get("preset", "")),
    }
    run = client.create_run(exp_id, run_name=name or f"job {job_id[:8]}", tags=tags)
    run_id, now = run.info.run_id, int(time.time() * 1000)
    params = [Param(k, str(v)[:6000]) for k, v in sorted(config.items())]
    series = [Metric(k, v, now, step) for k, v, step in loss_series(events)]
    series += [Metric(k, v, now, 0) for k, v in sorted(figures(metrics).items())]
    for start in range(0, len(params), 100):
        client.log_batch(run_id, params=params[start : start + 100])
    for start in range(0, len(series), BATCH):
        client.log_batch(run_id, metrics=series[start : start + BATCH])
    with tempfile.TemporaryDirectory(prefix="curiosity-mlflow-") as tmp:
        (Path(tmp) / "model_card.md").write_text(card)
        for file, key in artifacts.items():
            (Path(tmp) / file).write_bytes(blobs.get(key))
        client.log_artifacts(run_id, tmp)
    client.set_terminated(run_id, "FINISHED")
    return run_id
