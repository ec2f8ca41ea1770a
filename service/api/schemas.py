"""What the REST routes answer, as pydantic models: each route declares one (`response_model=`), so
the OpenAPI document at /openapi.json is the contract and /docs tells the truth.

The domain functions answer plain dicts; a route's model checks and documents them. A shape that
the domain also reads outside REST (a job, which the loop job reads; a model; a key, which the CLI
lists) is declared once in its domain module (JobView, ModelView, KeyView) and extended here.
`Read` keeps any field the model does not name (a figure added to a model's metrics, say) rather
than dropping it, and routes answer with `exclude_unset`, so a dict goes out with exactly its own
keys."""

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from curiosity.service.jobs.lifecycle import JobStatus, JobView, settable_fields
from curiosity.service.keys import KeyView
from curiosity.service.models.registry import ModelView
from curiosity.service.timestamps import Timestamp


class Read(BaseModel):
    model_config = ConfigDict(extra="allow")


# --- errors ---------------------------------------------------------------------------------------


class ProblemField(BaseModel):
    field: str = Field(
        description="The input that is wrong: a form part, a query parameter, `record.grasp.u`"
    )
    message: str


class Problem(BaseModel):
    """Every error, as application/problem+json (RFC 9457)."""

    type: str = Field(
        examples=["/problems/invalid-input"],
        description="A path here naming the problem; GET it for what the problem means",
    )
    title: str = Field(examples=["Invalid input"])
    status: int = Field(examples=[422])
    detail: str = Field(examples=["record.grasp.theta_deg: must be in [0, 180)"])
    errors: list[ProblemField] | None = Field(
        None, description="One entry per bad field, where there are fields"
    )


class ProblemMeaning(BaseModel):
    type: str = Field(examples=["/problems/invalid-input"])
    title: str
    status: int
    meaning: str = Field(description="What the problem means and, where it helps, what to do")


class ProblemList(BaseModel):
    problems: list[ProblemMeaning]


# --- health ---------------------------------------------------------------------------------------


class Health(Read):
    status: Literal["ok"]
    service: Literal["curiosity"] = Field(
        description="What answers: a script waiting for its own `curiosity serve` "
        "can tell it from another server on the port"
    )
    version: str = Field(description="The service's version")
    pid: int = Field(description="The answering process's id: the one a script started, or another")


class ReadyFor(Read):
    ingest: bool = Field(
        description="Records are taken: the database, the blob store and the disk are ok"
    )
    inference: bool = Field(
        description="/embed and /graspmap answer: that, and a promoted model is loaded"
    )
    retrieval: bool = Field(description="/retrieve answers: that, and a retrieval index is loaded")


class Readiness(Read):
    ready: bool = Field(
        description="Ready for what `?for=` asks (by default ingest, which needs no model): "
        "the status is 200 when true, 503 when not"
    )
    ready_for: ReadyFor = Field(
        description="Each kind of request, ready or not, whatever `?for=` asked"
    )
    checks: dict[str, str] = Field(
        description="database, blobs, disk: `ok` or why not; model, retrieval: what is "
        "served; corrupt_blobs: those this process read (never served)"
    )


# --- interactions ---------------------------------------------------------------------------------


class IngestAnswer(Read):
    id: str
    status: Literal["created", "duplicate"]


class GraspRead(Read):
    u: float
    v: float
    theta_deg: float
    success: bool
    angle_bin: int = Field(description="round(theta / 10) mod 18, derived by the server")


class PushRead(Read):
    x_start: float
    y_start: float
    x_final: float
    y_final: float
    z_height: float


class PokeRead(Read):
    series: list[list[float]] = Field(description="[t, reading] pairs, t increasing")
    slope: float | None = Field(
        description="Least-squares line through the series, derived by the server"
    )
    intercept: float | None


class ImageRead(Read):
    role: str = Field(description="image, image_before, image_after or view")
    sha256: str = Field(description="GET /blobs/{sha256} answers the bytes")
    width: int
    height: int
    content_type: str


class InteractionRead(Read):
    id: str
    kind: Literal["grasp", "push", "poke", "views"]
    robot_id: str
    object_id: str | None
    captured_at: Timestamp
    received_at: Timestamp
    meta: dict[str, Any]
    grasp: GraspRead | None = None
    push: PushRead | None = None
    poke: PokeRead | None = None
    images: list[ImageRead] = []


class InteractionPage(Read):
    items: list[InteractionRead]
    next_cursor: str | None = Field(
        description="Pass as `cursor` for the next page; null on the last"
    )


class Stats(Read):
    counts: dict[str, int] = Field(description="Records per kind")
    total: int
    robots: dict[str, int] = Field(
        description="Records per robot_id, for the `top` robots with the most"
    )
    robots_total: int = Field(description="Robots that sent records")
    objects: dict[str, int] = Field(
        description="Records per object_id, for the `top` objects with the most"
    )
    objects_total: int = Field(description="Objects with records")
    blobs: int = Field(description="Stored images")
    received_per_day: dict[str, dict[str, int]] = Field(
        description="Records per day of arrival (UTC, YYYY-MM-DD) and kind, over the last 30 days"
    )


# --- jobs and studies -----------------------------------------------------------------------------


class JobAccepted(Read):
    job_id: str
    status: JobStatus = "queued"


class JobRead(JobView):
    """A job: what it runs, its state and losses, and where it is in words."""

    model_config = Read.model_config

    phase: str = Field(
        description="Where it is, in words: queued, loading the data, stage 1, stage 2, distilling "
        "the grasp map, evaluating on the held-out objects, exporting and verifying, a loop's "
        "round and step, or its end"
    )
    step: list[int] | None = Field(description="[step, steps] of the stage being trained")
    eta_s: float | None = Field(
        description="Seconds to the last training step at the rate of the stage it trains "
        "(evaluation and export come after it); null when not training or too early "
        "to tell"
    )


class JobList(Read):
    items: list[JobRead]


# POST /jobs/study: the training fields of POST /jobs/train but those a study sets per job (tasks,
# head_only, seed), plus which variants and seeds to run. Documentation: the body is checked by
# curiosity.service.jobs.studies, as POST /jobs/train checks it, per variant.
StudyJobIn = create_model(
    "StudyJobIn",
    __doc__="POST /jobs/study: the training fields of POST /jobs/train (but tasks, head_only and "
    "seed), plus which variants and seeds to run.",
    preset=(str, "cpu"),
    variants=(
        list[str] | None,
        Field(
            None,
            description="Default all: all_tasks, identity_only, autoencoder, "
            "except_grasp, except_push, except_poke, except_identity",
        ),
    ),
    seeds=(
        list[int] | None,
        Field(
            None, description="Training seeds; every variant trains once per seed (default 0, 1, 2)"
        ),
    ),
    **settable_fields("tasks", "head_only", "seed"),
)


class StudyAccepted(Read):
    study_id: str
    jobs: dict[str, str] = Field(description="variant/seed -> job id")


class StudyJob(Read):
    id: str
    status: JobStatus
    progress: float
    model_id: str | None


class StudyRead(Read):
    id: str
    config: dict[str, Any]
    jobs: dict[str, StudyJob]
    status: Literal["running", "done"]
    table: dict[str, Any] | None = Field(
        description="The compiled comparison, once the last job has ended"
    )


# --- models ---------------------------------------------------------------------------------------


class ModelRead(ModelView):
    """A trained model: its evaluation, verification, retrieval index and provenance."""

    model_config = Read.model_config


class ModelList(Read):
    items: list[ModelRead]
    promoted: str | None = Field(description="The id of the served model")


class Promoted(Read):
    id: str
    promoted_at: Timestamp
    index_job_id: str | None = Field(
        description="The job that builds this model's retrieval index, if it had none"
    )


class Analysis(Read):
    status: Literal["ready", "running", "missing"]
    job_id: str | None = None


# --- inference ------------------------------------------------------------------------------------


class EmbedAnswer(Read):
    model_id: str
    dim: int
    normalized: bool
    embeddings: list[list[float]] = Field(description="One fc7 vector per image part, in order")


class RetrieveQuery(BaseModel):
    """POST /retrieve with a JSON body: search by a vector rather than an image."""

    model_config = ConfigDict(extra="forbid")

    embedding: list[float] = Field(
        description="An fc7 vector (POST /embed), of the served model's length"
    )
    k: int | None = Field(None, description="How many neighbours (default 10)")
    exclude_interaction_id: str | None = Field(
        None, description="Leave out this interaction's images"
    )
    min_score: float | None = Field(
        None, description="Leave out neighbours with a lower cosine similarity"
    )
    object_id: str | None = None
    kind: str | None = None
    robot_id: str | None = None
    split: str | None = Field(None, description="meta.split of the neighbour's record")
    category: str | None = Field(None, description="meta.category of the neighbour's record")


class Neighbor(Read):
    interaction_id: str
    object_id: str | None
    sha256: str = Field(description="GET /blobs/{sha256} answers the image")
    score: float = Field(description="Cosine similarity to the query")
    kind: str | None = None
    robot_id: str | None = None
    split: str | None = Field(None, description="meta.split of its record")
    category: str | None = Field(None, description="meta.category of its record")


class RetrieveAnswer(Read):
    model_id: str
    neighbors: list[Neighbor] = Field(description="Best first")


class Grasp2D(Read):
    u: float = Field(description="Pixels of the request image")
    v: float
    theta_deg: float
    p: float = Field(description="Success probability")


class GraspMapAnswer(Read):
    model_id: str
    angles_deg: list[float]
    stride: float = Field(description="Pixels of the request image between map cells")
    offset: float = Field(description="Pixel position of cell (0, 0)")
    shape: list[int] = Field(description="[angles, rows, cols]")
    probabilities: list[float] = Field(
        description="Success probability of each angle at each cell, row-major over "
        "`shape` (the same layout as gRPC's GraspMapResponse)"
    )
    best: Grasp2D
    top: list[Grasp2D]


# --- keys -----------------------------------------------------------------------------------------


class KeyIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scopes: list[Literal["ingest", "train", "infer", "admin"]] = Field(min_length=1)
    name: str = Field("", max_length=128, description="Who or what the key is for")


class KeyRead(KeyView):
    model_config = Read.model_config


class KeyCreated(KeyRead):
    secret: str = Field(description="The key itself: shown once, only its hash is kept")


class KeyList(Read):
    items: list[KeyRead]


class QuarantineRead(Read):
    """A quarantined record: kept, but in no later training snapshot."""

    id: str
    quarantined_at: str | None
    reason: str


class DeletedRead(Read):
    __doc__ = (
        "A deleted record; `images` are the blobs it linked (`curiosity blobs sweep` removes "
        "unreferenced ones)."
    )

    id: str
    deleted: bool
    images: list[str]
