"""Jobs: created by the API, claimed and run by workers, watched by everyone.

The job row is the record of what must run. A worker claims a queued job by a conditional update
(so a second delivery of the same job does nothing), renews its lease with heartbeats, and the
reaper puts a running job whose heartbeat went stale back in the queue. Cancel is a flag that the
training loop reads. Every job has the key that started it as its owner: the key's queue limit
counts it, and only that key (or an admin) sees, watches and cancels it."""

import uuid
from datetime import datetime, timedelta
from typing import TYPE_CHECKING, Any, Literal, cast, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model
from sqlalchemy import CursorResult, Executable, delete, func, insert, select, text, true, update
from sqlalchemy import cast as sql_cast
from sqlalchemy.orm import Session

from curiosity.service.config import Settings
from curiosity.service.errors import Conflict, InvalidInput, NotFound, TooManyRequests, invalid
from curiosity.service.jobs.broker import send_job
from curiosity.service.jobs.presets import JOB_FIELDS, PRESETS, TASK_KINDS, check_preset
from curiosity.service.storage.tables import Interaction, Job, JobEvent, JobRank, JobRecord
from curiosity.service.timestamps import Timestamp, utcnow

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]
QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = get_args(JobStatus)
TERMINAL = (SUCCEEDED, FAILED, CANCELED)
# what a job does (workers/runner.py runs each)
JobKind = Literal["train", "evaluate", "index", "analysis", "export", "loop"]
KINDS = get_args(JobKind)


def settable_fields(*leave_out: str) -> dict[str, Any]:
    """create_model's fields for the TrainConfig fields a job may set
    (presets.JOB_FIELDS), each optional."""
    return {
        name: (spec.type | None, Field(None, description=spec.doc or None, **spec.bounds))
        for name, spec in JOB_FIELDS.items()
        if name not in leave_out
    }


# POST /jobs/train: the TrainConfig fields a job may set (presets.JOB_FIELDS: types, bounds and docs
# written once, beside the field), and what only a job has. Every field is optional; the preset
# gives the rest. Strict: an integer is a JSON integer (not "300", not 3e2, not true).
if TYPE_CHECKING:

    class TrainJobIn(BaseModel):
        """What a type checker sees of the model built below: the fields read by name here."""

        preset: str
        tasks: list[str] | None
        grasp_angles: str | None
        init_from_model: str | None

else:
    TrainJobIn = create_model(
        "TrainJobIn",
        __config__=ConfigDict(extra="forbid", allow_inf_nan=False, strict=True),
        __doc__="POST /jobs/train. Every field is optional; the preset gives the rest.",
        preset=(str, Field("cpu", max_length=32)),
        **settable_fields(),
        init_from_model=(
            str | None,
            Field(
                None,
                max_length=36,
                description="Fine-tune: start from this stored model's weights (every tensor of "
                "the same name and shape; fresh optimisers) instead of the Gaussian init. Its "
                "network (input_size, conv1_stride, width, grasp_angles) must be this job's",
            ),
        ),
        evaluate=(bool, True),
        name=(str, Field("", max_length=128)),
    )


# the fields that shape a network's weights: a job fine-tunes a model only of the same ones
NETWORK_FIELDS = ("input_size", "conv1_stride", "width", "grasp_angles")


class EvaluateJobIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    model_id: str = Field(max_length=36)


ACTIVE = (QUEUED, RUNNING)


def check_queue_room(
    session: Session, owner: str, limit: int, adding: int = 1, what: str = "this job"
) -> None:
    """429 (with Retry-After) when `owner` has so many jobs queued or running that `adding` more
    would pass `limit`. Call it in the transaction that then creates the jobs: on PostgreSQL it
    takes a lock per owner until that transaction ends (SQLite's write transactions are one at a
    time already), so two requests at once cannot both take the last room."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(
            text("SELECT pg_advisory_xact_lock(hashtextextended(:owner, 0))"), {"owner": owner}
        )
    active = session.execute(
        select(func.count()).select_from(Job).where(Job.owner == owner, Job.status.in_(ACTIVE))
    ).scalar_one()
    if adding > limit:
        raise TooManyRequests(
            f"{what} needs {adding} jobs, more than a key may have queued or running at once "
            f"(the limit is {limit} jobs a key): ask for fewer"
        )
    if active + adding > limit:
        needs = "" if adding == 1 else f" and {what} needs {adding}"
        raise TooManyRequests(
            f"this key has {active} jobs queued or running{needs}; the limit is {limit} jobs a "
            "key: wait for one to end (or cancel one)"
        )


def _is_eval():
    """meta.split == "eval" (held-out objects), on SQLite and PostgreSQL alike."""
    return func.coalesce(Interaction.meta["split"].as_string(), "") == "eval"


def _trainable():
    """Records training may use: every split but eval, and none an admin quarantined."""
    return ~_is_eval() & Interaction.quarantined_at.is_(None)


def training_counts(session: Session) -> dict[str, int]:
    """Records per kind that training may use (every split but eval, none quarantined)."""
    rows = session.execute(
        select(Interaction.kind, func.count()).where(_trainable()).group_by(Interaction.kind)
    ).all()
    return dict(rows)


def parse_train_config(session: Session, body: dict[str, Any]) -> dict[str, Any]:
    """The job config for a POST /jobs/train body: 422 naming the field for a bad one, or for a
    task with no data to learn from."""
    try:
        spec = TrainJobIn.model_validate(body)
    except ValidationError as e:
        raise invalid(e, "body") from None
    check_preset(spec.preset)
    tasks = spec.tasks or list(PRESETS[spec.preset].tasks)
    counts = training_counts(session)
    for task in tasks:
        if sum(counts.get(kind, 0) for kind in TASK_KINDS[task]) == 0:
            kinds = " or ".join(TASK_KINDS[task])
            raise InvalidInput(
                f"tasks: no {kinds} records to train the {task} task on", field="tasks"
            )
    config = spec.model_dump(exclude_none=True)
    config["tasks"] = tasks
    if spec.init_from_model is not None:
        _check_init_from(session, spec)
    return config


def _check_init_from(session: Session, spec: TrainJobIn) -> None:
    """422 naming init_from_model when the model is not stored, has no checkpoint, or
    is of another network."""
    from curiosity.service.jobs.presets import make_config
    from curiosity.service.storage.tables import TrainedModel

    source = session.get(TrainedModel, spec.init_from_model)
    if source is None:
        raise InvalidInput(
            f"init_from_model: no model with id {spec.init_from_model}", field="init_from_model"
        )
    if not source.checkpoint:
        raise InvalidInput(
            f"init_from_model: model {source.id} has no checkpoint to start from",
            field="init_from_model",
        )
    mine = make_config(spec.preset, grasp_angles=spec.grasp_angles)
    for name in NETWORK_FIELDS:
        theirs = (source.config or {}).get(name)
        if theirs != getattr(mine, name):
            raise InvalidInput(
                f"init_from_model: model {source.id} has {name} {theirs!r}, this job "
                f"{getattr(mine, name)!r}: a job fine-tunes a model of its own network only",
                field="init_from_model",
            )


def create_job(
    session: Session, *, kind: str, config: dict, owner: str, commit: bool = True
) -> Job:
    """A queued job row of `owner` (Principal.owner) and its first event; committed unless `commit`
    is False (a study creates all its jobs in one transaction)."""
    job = Job(
        id=str(uuid.uuid4()), kind=kind, status=QUEUED, config=config, sent_at=utcnow(), owner=owner
    )
    session.add(job)
    session.add(JobEvent(job_id=job.id, type="status", data={"status": QUEUED}))
    if commit:
        session.commit()
    return job


def start_job(session: Session, settings: Settings, *, kind: str, config: dict, owner: str) -> Job:
    """Create the job and hand it to the workers: what every route that starts work calls, for the
    key that asked (`owner`), 429 first if that key has its most jobs queued or running. (If the
    send is lost, the reaper sends it again: the row is the record of what must run.) The job and
    whatever the session holds uncommitted are committed together."""
    check_queue_room(session, owner, settings.max_queued_jobs_per_key)
    job = create_job(session, kind=kind, config=config, owner=owner)
    send_job(settings, job.id, copies=ranks(job))
    return job


def _changed(session: Session, statement: Executable) -> int:
    """How many rows an UPDATE or DELETE changed (Session.execute is typed to give any Result;
    for these it is a CursorResult)."""
    return cast(CursorResult, session.execute(statement)).rowcount


def ranks(job: Job) -> int:
    """How many workers a job takes at once: its data-parallel ranks (1 for every other job)."""
    return int((job.config or {}).get("workers") or 1) if job.kind == "train" else 1


def get_job(session: Session, job_id: str, owner: str | None = None) -> Job:
    """The job; 404 if there is none, or if `owner` is given (Principal.jobs_of) and it is another
    key's: the answer is the same, so a key learns nothing of other keys' jobs."""
    job = session.get(Job, job_id)
    if job is None or (owner is not None and job.owner != owner):
        raise NotFound(f"no job with id {job_id}", field="id")
    return job


def owns(session: Session, owner: str | None, job_ids) -> bool:
    """Whether `owner` (Principal.jobs_of; None: an admin) may see every one of `job_ids`."""
    ids = set(job_ids)
    return owner is None or session.scalar(
        select(func.count()).select_from(Job).where(Job.id.in_(ids), Job.owner == owner)
    ) == len(ids)


class JobView(BaseModel):
    """A job as every answer shows it: the REST routes (and so the CLI and the dashboard) and the
    loop job, which reads its rounds' training jobs through it."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: JobKind
    status: JobStatus
    config: dict[str, Any]
    progress: float = Field(description="0 to 1")
    losses: dict[str, Any] = Field(description="Per task: the latest loss and its history")
    model_id: str | None
    error: str | None
    snapshot: dict[str, Any] | None = Field(
        description="The records the job trains on, fixed when it starts"
    )
    attempts: int
    cancel_requested: bool
    created_at: Timestamp | None
    started_at: Timestamp | None
    finished_at: Timestamp | None
    heartbeat_at: Timestamp | None
    result: dict[str, Any] | None = Field(
        None,
        description="What the job made other than a model: an export's "
        "counts per kind and split, its files (name, size, sha256), its fingerprint; "
        "a loop's rounds and the random sampler's held-out success",
    )


def to_dict(job: Job) -> dict:
    return JobView.model_validate(job).model_dump()


def list_jobs(
    session: Session, *, status: str | None = None, limit: int = 50, owner: str | None = None
) -> list[dict]:
    """The newest jobs, `owner`'s only when given (Principal.jobs_of)."""
    query = select(Job).order_by(Job.created_at.desc()).limit(limit)
    if status:
        query = query.where(Job.status == status)
    if owner is not None:
        query = query.where(Job.owner == owner)
    return [to_dict(j) for j in session.scalars(query)]


def cancel(session: Session, job_id: str, owner: str | None = None) -> Job:
    """A queued job ends now; a running one at its next check of the flag. 404 for a job that is
    not `owner`'s, as get_job."""
    job = get_job(session, job_id, owner)
    if job.status in TERMINAL:
        raise Conflict(f"job {job_id} has already ended ({job.status})", field="id")
    ended = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.status == QUEUED)
        .values(status=CANCELED, cancel_requested=True, finished_at=utcnow()),
    )
    if ended:
        session.add(JobEvent(job_id=job_id, type="status", data={"status": CANCELED}))
    else:
        session.execute(update(Job).where(Job.id == job_id).values(cancel_requested=True))
    session.commit()
    session.refresh(job)
    return job


# --- the worker's side ----------------------------------------------------------------------------


def claim(session: Session, job_id: str, worker: str) -> bool:
    """Take the job's lease if it is queued; False if another worker has it or it has ended."""
    now = utcnow()
    claimed = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.status == QUEUED, Job.cancel_requested.is_(False))
        .values(
            status=RUNNING,
            worker=worker,
            heartbeat_at=now,
            started_at=func.coalesce(Job.started_at, now),
            attempts=Job.attempts + 1,
        ),
    )
    if claimed:
        session.add(
            JobEvent(job_id=job_id, type="status", data={"status": RUNNING, "worker": worker})
        )
        n = ranks(session.get_one(Job, job_id))
        if n > 1:  # this worker is rank 0; ranks 1..n-1 are free for the job's other messages
            session.execute(delete(JobRank).where(JobRank.job_id == job_id))
            session.execute(update(Job).where(Job.id == job_id).values(rendezvous=None))
            session.add_all(JobRank(job_id=job_id, rank=r, status="free") for r in range(1, n))
    session.commit()
    return bool(claimed)


def claim_rank(session: Session, job_id: str, worker: str) -> int | None:
    """A free rank (1..N-1) of a running data-parallel job, by a conditional update; None when
    every rank is taken, the job is not running, or it has one rank."""
    free = session.scalars(
        select(JobRank.rank)
        .join(Job, Job.id == JobRank.job_id)
        .where(JobRank.job_id == job_id, JobRank.status == "free", Job.status == RUNNING)
        .order_by(JobRank.rank)
    )
    for rank in list(free):
        taken = _changed(
            session,
            update(JobRank)
            .where(JobRank.job_id == job_id, JobRank.rank == rank, JobRank.status == "free")
            .values(status=RUNNING, worker=worker, heartbeat_at=utcnow()),
        )
        if taken:
            session.add(
                JobEvent(
                    job_id=job_id,
                    type="log",
                    data={"message": f"rank {rank} joined", "worker": worker},
                )
            )
            session.commit()
            return rank
    session.commit()
    return None


def rank_heartbeat(
    session: Session, job_id: str, rank: int, worker: str, done: bool = False
) -> Job | None:
    """Renew a rank's lease (or end it: `done`); None if lost (the job was re-queued): stop."""
    values = {"heartbeat_at": utcnow()} | ({"status": "done"} if done else {})
    renewed = _changed(
        session,
        update(JobRank)
        .where(
            JobRank.job_id == job_id,
            JobRank.rank == rank,
            JobRank.worker == worker,
            JobRank.status == RUNNING,
        )
        .values(**values),
    )
    session.commit()
    job = session.get(Job, job_id) if renewed else None
    return job if job is not None and job.status == RUNNING else None


def set_rendezvous(session: Session, job_id: str, worker: str, address: str) -> bool:
    """Rank 0 says where the other ranks find it (host:port of its TCPStore)."""
    done = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == RUNNING)
        .values(rendezvous=address),
    )
    session.commit()
    return bool(done)


def requeue(session: Session, job_id: str, worker: str, reason: str) -> bool:
    """Rank 0 gives its job back (another rank is gone): queued again, for all its ranks, to resume
    from the last checkpoint. The caller sends it again."""
    done = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == RUNNING)
        .values(status=QUEUED, worker=None, rendezvous=None, sent_at=utcnow()),
    )
    if done:
        session.execute(delete(JobRank).where(JobRank.job_id == job_id))
        session.add(
            JobEvent(job_id=job_id, type="status", data={"status": QUEUED, "reason": reason})
        )
    session.commit()
    return bool(done)


def fail(session: Session, job_id: str, error: str) -> bool:
    """A running job fails, whoever holds it (a rank other than 0 hit an error of its own)."""
    done = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.status == RUNNING)
        .values(status=FAILED, finished_at=utcnow(), error=error),
    )
    if done:
        session.add(JobEvent(job_id=job_id, type="status", data={"status": FAILED, "error": error}))
    session.commit()
    return bool(done)


def take_snapshot(session: Session, job_id: str) -> dict:
    """Fix the job's dataset as the training records present now (none quarantined), once: a
    resumed job keeps it. One short write transaction: the dataset is read afterwards, in a read
    transaction (workers/runner.py), so that ingest is never held up by a loading job."""
    job = get_job(session, job_id)
    if job.snapshot:
        return job.snapshot
    session.execute(
        insert(JobRecord).from_select(
            ["job_id", "interaction_seq"],
            select(sql_cast(job_id, JobRecord.job_id.type), Interaction.seq).where(_trainable()),
        )
    )
    counts = dict(
        session.execute(
            select(Interaction.kind, func.count())
            .join(JobRecord, JobRecord.interaction_seq == Interaction.seq)
            .where(JobRecord.job_id == job_id)
            .group_by(Interaction.kind)
        ).all()
    )
    job.snapshot = {"counts": counts, "taken_at": utcnow().isoformat()}
    session.commit()
    return job.snapshot


def heartbeat(session: Session, job_id: str, worker: str, **fields) -> Job | None:
    """Renew the lease (and store progress); None if the lease is lost: the worker must stop."""
    renewed = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == RUNNING)
        .values(heartbeat_at=utcnow(), **fields),
    )
    session.commit()
    return session.get(Job, job_id) if renewed else None


def add_event(session: Session, job_id: str, type_: str, data: dict) -> None:
    session.add(JobEvent(job_id=job_id, type=type_, data=data))
    session.commit()


def finish(
    session: Session,
    job_id: str,
    worker: str,
    status: str,
    *,
    model_id: str | None = None,
    error: str | None = None,
    result: dict | None = None,
) -> bool:
    values = dict(status=status, finished_at=utcnow(), error=error)
    if result is not None:
        values["result"] = result
    if status == SUCCEEDED:
        values["progress"] = 1.0
    if model_id:
        values["model_id"] = model_id
    done = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == RUNNING)
        .values(**values),
    )
    if done:
        session.add(
            JobEvent(
                job_id=job_id,
                type="status",
                data={"status": status, "model_id": model_id, "error": error},
            )
        )
    session.commit()
    return bool(done)


def reap(
    session: Session, *, lease_s: float, resend_s: float, now: datetime | None = None
) -> list[str]:
    """Re-queue running jobs whose heartbeat is stale, or one of whose ranks' is; the ids of jobs
    to (re)send to the broker, each once per message to send (N for a job of N ranks)."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=lease_s)
    stale = list(
        session.scalars(select(Job.id).where(Job.status == RUNNING, Job.heartbeat_at < cutoff))
    )
    stale_rank = list(
        session.scalars(
            select(JobRank.job_id)
            .join(Job, Job.id == JobRank.job_id)
            .where(Job.status == RUNNING, JobRank.status == RUNNING, JobRank.heartbeat_at < cutoff)
            .distinct()
        )
    )
    stale = stale + [j for j in stale_rank if j not in stale]
    for job_id in stale:
        lost_rank = job_id in stale_rank
        requeued = _changed(
            session,
            update(Job)
            .where(
                Job.id == job_id,
                Job.status == RUNNING,
                true() if lost_rank else Job.heartbeat_at < cutoff,
            )
            .values(status=QUEUED, worker=None, rendezvous=None, sent_at=now),
        )
        if requeued:
            session.execute(delete(JobRank).where(JobRank.job_id == job_id))
            session.add(
                JobEvent(
                    job_id=job_id, type="status", data={"status": QUEUED, "reason": "worker lost"}
                )
            )
    forgotten = list(
        session.scalars(
            select(Job.id).where(
                Job.status == QUEUED, Job.sent_at < now - timedelta(seconds=resend_s)
            )
        )
    )
    if forgotten:
        session.execute(update(Job).where(Job.id.in_(forgotten)).values(sent_at=now))
    session.commit()
    return [
        job.id
        for job in session.scalars(select(Job).where(Job.id.in_(stale + forgotten)))
        for _ in range(ranks(job))
    ]


def latest_for_model(session: Session, kind: str, model_id: str) -> Job | None:
    candidates = session.scalars(
        select(Job).where(Job.kind == kind).order_by(Job.created_at.desc()).limit(50)
    )
    return next((j for j in candidates if j.config.get("model_id") == model_id), None)


def events_after(session: Session, job_id: str, after: int = 0, limit: int = 500) -> list[JobEvent]:
    return list(
        session.scalars(
            select(JobEvent)
            .where(JobEvent.job_id == job_id, JobEvent.seq > after)
            .order_by(JobEvent.seq)
            .limit(limit)
        )
    )


def job_figures(session: Session, recent: int = 10_000) -> tuple[dict, dict, dict, dict]:
    """For /metrics: jobs per (kind, status); the durations in seconds of the `recent` last ended
    jobs per (kind, status); each running training job's steps a second over its last two
    progress reports of one stage; the unreadable images all jobs of each kind found."""
    counts = {
        (k, s): n
        for k, s, n in session.execute(
            select(Job.kind, Job.status, func.count()).group_by(Job.kind, Job.status)
        )
    }
    unreadable = {
        k: int(n or 0)
        for k, n in session.execute(select(Job.kind, func.sum(Job.unreadable)).group_by(Job.kind))
    }
    durations: dict[tuple[str, str], list[float]] = {}
    ended = session.execute(
        select(Job.kind, Job.status, Job.started_at, Job.finished_at)
        .where(Job.status.in_(TERMINAL), Job.started_at.is_not(None), Job.finished_at.is_not(None))
        .order_by(Job.finished_at.desc())
        .limit(recent)
    )
    for kind, status, started, finished in ended:
        assert started is not None and finished is not None  # the query asks for both
        durations.setdefault((kind, status), []).append(
            max(0.0, (finished - started).total_seconds())
        )
    speeds = {}
    for job_id in session.scalars(select(Job.id).where(Job.status == RUNNING, Job.kind == "train")):
        last = list(
            session.scalars(
                select(JobEvent)
                .where(JobEvent.job_id == job_id, JobEvent.type == "progress")
                .order_by(JobEvent.seq.desc())
                .limit(2)
            )
        )
        if len(last) == 2 and last[0].data.get("stage") == last[1].data.get("stage"):
            seconds = (last[0].at - last[1].at).total_seconds()
            if seconds > 0:
                speeds[job_id] = (
                    last[0].data.get("step", 0) - last[1].data.get("step", 0)
                ) / seconds
    return counts, durations, speeds, unreadable
