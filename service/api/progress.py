"""Where a running job is, for a person watching it: its phase and, while it trains, the time left
to its last training step. Read from the job row and its progress events, so that GET /jobs/{id}
answers it to the CLI and the dashboard alike.

A training job's progress is shared out by the worker: 0.9 for the training steps and 0.1 after
them when it evaluates (evaluation on the held-out objects up to 0.95, then the ONNX export and its
verification), all of it for the steps when it does not. Its progress events (one every half
second at most) carry the stage, the step and the share of the training steps done, so the phase
after the last step is read from the row's progress: no event marks the end of training."""

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from curiosity.service.jobs.lifecycle import QUEUED, RUNNING, TERMINAL
from curiosity.service.storage.tables import Job, JobEvent
from curiosity.service.timestamps import utcnow

TRAINING_SHARE = 0.9  # of a job that evaluates: the rest is evaluation, export and verification
EVALUATED = 0.95  # what the worker reports once evaluation is done
STAGES = {1: "stage 1", 2: "stage 2", 3: "distilling the grasp map"}
MIN_SPAN_S = 2.0  # progress events at least this far apart before the rate is trusted


def _aware(at: datetime) -> datetime:
    from datetime import timezone

    return at if at.tzinfo else at.replace(tzinfo=timezone.utc)  # SQLite gives back naive UTC


def _events(session: Session, job_id: str) -> tuple[JobEvent | None, JobEvent | None]:
    """The last progress event of the job's current attempt (since it last started running), and
    the first of the same stage in it: stages step at different rates (a distillation step costs
    several of stage 1's), so the rate is the current stage's."""
    started = (
        session.scalar(
            select(JobEvent.seq)
            .where(
                JobEvent.job_id == job_id,
                JobEvent.type == "status",
                JobEvent.data["status"].as_string() == RUNNING,
            )
            .order_by(JobEvent.seq.desc())
            .limit(1)
        )
        or 0
    )
    progress = select(JobEvent).where(
        JobEvent.job_id == job_id, JobEvent.type == "progress", JobEvent.seq > started
    )
    last = session.scalar(progress.order_by(JobEvent.seq.desc()).limit(1))
    if last is None:
        return None, None
    first = session.scalar(
        progress.where(JobEvent.data["stage"].as_integer() == last.data.get("stage"))
        .order_by(JobEvent.seq)
        .limit(1)
    )
    return first or last, last


def describe_ended(status: str) -> dict:
    """A job that is not running: queued, or its end."""
    return {"phase": status, "step": None, "eta_s": None}


def describe(session: Session, job: Job) -> dict:
    """{"phase", "step", "eta_s"}: the phase in words; [step, steps] of the stage being trained
    (else None); seconds to the last training step at the current stage's rate in this attempt
    (None when not training, or too early to tell; evaluation and export come after it)."""
    if job.status in TERMINAL or job.status == QUEUED:
        return describe_ended(job.status)
    if job.kind == "loop":  # its latest step, in words: "round 2 of 3: training from model ..."
        last = session.scalar(
            select(JobEvent)
            .where(JobEvent.job_id == job.id, JobEvent.type == "loop")
            .order_by(JobEvent.seq.desc())
            .limit(1)
        )
        return {
            "phase": last.data.get("phase", "running") if last else "running",
            "step": None,
            "eta_s": None,
        }
    if job.kind != "train":
        return {
            "phase": {
                "evaluate": "evaluating on the held-out objects",
                "index": "building the retrieval index",
                "analysis": "analysing the units",
                "export": "exporting the records",
            }.get(job.kind, "running"),
            "step": None,
            "eta_s": None,
        }
    evaluates = (job.config or {}).get("evaluate", True)
    share = TRAINING_SHARE if evaluates else 1.0
    first, last = _events(session, job.id)
    trained = last is not None and last.data.get("progress", 0) >= 1.0
    if evaluates and (job.progress or 0) >= EVALUATED - 1e-9:
        return {"phase": "exporting and verifying", "step": None, "eta_s": None}
    if evaluates and ((job.progress or 0) >= share - 1e-9 or trained):
        return {"phase": "evaluating on the held-out objects", "step": None, "eta_s": None}
    if not evaluates and ((job.progress or 0) >= 1.0 - 1e-9 or trained):
        return {"phase": "exporting and verifying", "step": None, "eta_s": None}
    if first is None or last is None:  # no progress event yet (both or neither)
        return {"phase": "loading the data", "step": None, "eta_s": None}
    data = last.data
    eta = None
    span = (_aware(last.at) - _aware(first.at)).total_seconds()
    done = data.get("progress", 0) - first.data.get("progress", 0)
    if span >= MIN_SPAN_S and done > 0:
        since = (utcnow() - _aware(last.at)).total_seconds()
        eta = max(0.0, (1.0 - data.get("progress", 0)) * span / done - since)
    return {
        "phase": STAGES.get(data.get("stage", 0), f"stage {data.get('stage')}"),
        "step": [data.get("step"), data.get("steps")],
        "eta_s": eta,
    }
