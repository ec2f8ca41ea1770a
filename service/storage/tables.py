"""The database schema: SQLAlchemy 2 models. Alembic revisions under migrations/ follow these."""

from datetime import datetime
from typing import ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from curiosity.service.timestamps import utcnow

# Stable constraint names so that migrations generated on SQLite and PostgreSQL agree.
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


# 64-bit on PostgreSQL; SQLite autoincrements only an INTEGER primary key
SeqInt = BigInteger().with_variant(Integer, "sqlite")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    # every row class here is mapped to a Table (DeclarativeBase types it as any FromClause)
    __table__: ClassVar[Table]


class Robot(Base):
    __tablename__ = "robots"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    first_seen: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Object(Base):
    __tablename__ = "objects"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    first_seen: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Blob(Base):
    """An image in the blob store, keyed by the sha256 of its bytes (computed by the server)."""

    __tablename__ = "blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(Integer)
    content_type: Mapped[str] = mapped_column(String(32))
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Interaction(Base):
    """One interaction record. Kind-specific fields are typed columns, null for other kinds."""

    __tablename__ = "interactions"
    __table_args__ = (
        Index("ix_interactions_kind_seq", "kind", "seq"),
        Index("ix_interactions_robot_seq", "robot_id", "seq"),
        Index("ix_interactions_object_seq", "object_id", "seq"),
        Index("ix_interactions_captured_at", "captured_at"),
    )

    # `seq` orders records by arrival and is the pagination cursor; `id` is the client's UUID.
    seq: Mapped[int] = mapped_column(SeqInt, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(36), unique=True)
    kind: Mapped[str] = mapped_column(String(8))
    robot_id: Mapped[str] = mapped_column(ForeignKey("robots.id"))
    object_id: Mapped[str | None] = mapped_column(ForeignKey("objects.id"))
    captured_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    meta: Mapped[dict] = mapped_column(JSON, default=dict)
    # sha256 of the canonical record and its image hashes: a replay matches it, a conflict does not
    content_hash: Mapped[str] = mapped_column(String(64))

    # grasp
    u: Mapped[float | None] = mapped_column(Float)
    v: Mapped[float | None] = mapped_column(Float)
    theta_deg: Mapped[float | None] = mapped_column(Float)
    success: Mapped[bool | None] = mapped_column(Boolean)
    angle_bin: Mapped[int | None] = mapped_column(Integer)
    # push
    x_start: Mapped[float | None] = mapped_column(Float)
    y_start: Mapped[float | None] = mapped_column(Float)
    x_final: Mapped[float | None] = mapped_column(Float)
    y_final: Mapped[float | None] = mapped_column(Float)
    z_height: Mapped[float | None] = mapped_column(Float)
    # poke: the raw series and the line the server fits to it
    poke_series: Mapped[list | None] = mapped_column(JSON)
    poke_slope: Mapped[float | None] = mapped_column(Float)
    poke_intercept: Mapped[float | None] = mapped_column(Float)
    # set by an admin (POST /interactions/{id}/quarantine): the record stays, but no
    # later snapshot holds it
    quarantined_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    quarantine_reason: Mapped[str | None] = mapped_column(String(256))

    images: Mapped[list["InteractionImage"]] = relationship(
        order_by="InteractionImage.position", cascade="all, delete-orphan", lazy="selectin"
    )


class InteractionImage(Base):
    """Links an interaction to its images, in order, each with its role."""

    __tablename__ = "interaction_images"

    interaction_seq: Mapped[int] = mapped_column(
        SeqInt, ForeignKey("interactions.seq"), primary_key=True
    )
    position: Mapped[int] = mapped_column(Integer, primary_key=True)
    role: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"), index=True)

    blob: Mapped[Blob] = relationship(lazy="joined")


class ApiKey(Base):
    """An API key, stored as the sha256 of its secret; `prefix` identifies it to people."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    prefix: Mapped[str] = mapped_column(String(16), index=True)
    secret_hash: Mapped[str] = mapped_column(String(64), unique=True)
    scopes: Mapped[str] = mapped_column(Text)  # comma-separated
    name: Mapped[str] = mapped_column(String(128), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Job(Base):
    """A job a worker runs (training, evaluation, indexing, analysis). This row, not the broker, is
    the record of what must run: a worker claims it by a conditional update, heartbeats while it
    runs, and checkpoints."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_status_heartbeat", "status", "heartbeat_at"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    kind: Mapped[str] = mapped_column(
        String(16)
    )  # train | evaluate | index | analysis (jobs.lifecycle.KINDS)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    config: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    sent_at: Mapped[datetime | None] = mapped_column(
        DateTime(timezone=True)
    )  # last handed to the broker
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    worker: Mapped[str | None] = mapped_column(String(128))  # who holds the lease
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    losses: Mapped[dict] = mapped_column(JSON, default=dict)  # latest loss of each task
    snapshot: Mapped[dict] = mapped_column(JSON, default=dict)  # counts of the records it trains on
    checkpoint: Mapped[str | None] = mapped_column(String(64))  # blob key of the latest checkpoint
    model_id: Mapped[str | None] = mapped_column(String(36))
    error: Mapped[str | None] = mapped_column(Text)
    owner: Mapped[str | None] = mapped_column(
        String(32), index=True
    )  # the key that started it ("key:<id>", "admin")
    rendezvous: Mapped[str | None] = mapped_column(
        String(128)
    )  # host:port of rank 0's TCPStore (a data-parallel job)
    # stored images the job found missing or undecodable, whose records it left out
    # (service/interactions/stored.py)
    unreadable: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # what a job made other than a model: an export's summary, its files as blob
    # keys (service/exchange)
    result: Mapped[dict | None] = mapped_column(JSON)


class JobRank(Base):
    """Ranks 1..N-1 of a data-parallel job while it runs (rank 0 is the job row's own lease): each
    claimed by one worker with a conditional update, heartbeating on its own. Made afresh by each
    claim of rank 0, deleted when the job is re-queued."""

    __tablename__ = "job_ranks"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    rank: Mapped[int] = mapped_column(Integer, primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="free")  # free | running | done
    worker: Mapped[str | None] = mapped_column(String(128))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class JobRecord(Base):
    """The dataset snapshot: the records present when the job started, fixed for its life."""

    __tablename__ = "job_records"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    interaction_seq: Mapped[int] = mapped_column(
        SeqInt, ForeignKey("interactions.seq"), primary_key=True
    )


class JobEvent(Base):
    """What a job reported as it ran (progress, losses, stage changes): the server-sent events."""

    __tablename__ = "job_events"

    seq: Mapped[int] = mapped_column(SeqInt, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    type: Mapped[str] = mapped_column(String(16))  # status | progress | log
    data: Mapped[dict] = mapped_column(JSON)


class TrainedModel(Base):
    """A trained network: its config, evaluation tables, checkpoint and exported artifacts."""

    __tablename__ = "models"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    name: Mapped[str] = mapped_column(
        String(128), default=""
    )  # e.g. "ours", "except grasp", "random init"
    preset: Mapped[str] = mapped_column(String(32))
    config: Mapped[dict] = mapped_column(JSON)
    stats: Mapped[dict] = mapped_column(JSON, default=dict)  # target standardisation
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)  # the evaluation tables
    checkpoint: Mapped[str | None] = mapped_column(String(64))  # blob key
    artifacts: Mapped[dict] = mapped_column(
        JSON, default=dict
    )  # name -> blob key (embed.onnx, grasp.onnx)
    verification: Mapped[dict] = mapped_column(JSON, default=dict)
    gallery: Mapped[dict | None] = mapped_column(
        JSON
    )  # the persisted retrieval index (curiosity.service.serving.gallery)
    analysis: Mapped[dict | None] = mapped_column(JSON)  # top units and neighbours (dashboard)
    promoted_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class GalleryAddition(Base):
    """Images embedded into a model's retrieval gallery after its index was built (by an API
    process keeping it current): the records in (after_seq, last_seq], their vectors and gallery
    rows in the blob store. Additions chain (each starts where the one before ended; one per start,
    by the unique constraint), so every API process, and one started later, applies the same
    vectors in the same order instead of embedding them again
    (curiosity.service.serving.gallery)."""

    __tablename__ = "gallery_additions"
    __table_args__ = (UniqueConstraint("model_id", "after_seq"),)

    id: Mapped[int] = mapped_column(SeqInt, primary_key=True, autoincrement=True)
    model_id: Mapped[str] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"))
    after_seq: Mapped[int] = mapped_column(BigInteger)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    count: Mapped[int] = mapped_column(Integer)
    vectors: Mapped[str] = mapped_column(String(64))  # blob key: float32, count x dim, as embedded
    rows: Mapped[str] = mapped_column(String(64))  # blob key: the gallery rows, JSON
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Study(Base):
    """The paper's comparison as one request: a training job per variant (all tasks, identity only,
    auto-encoder, each "except one task" ablation) on the same data, compiled into one table."""

    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    config: Mapped[dict] = mapped_column(JSON)
    jobs: Mapped[dict] = mapped_column(JSON)  # variant -> job id
    table: Mapped[dict | None] = mapped_column(
        JSON
    )  # the compiled comparison, once every job has ended
    markdown: Mapped[str | None] = mapped_column(Text)
    csv: Mapped[str | None] = mapped_column(Text)
