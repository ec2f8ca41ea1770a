"""One typed settings class; every `CURIOSITY_` variable is a field here."""

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CURIOSITY_", extra="ignore")

    data_dir: Path = Field(
        Path("./curiosity-data"), description="Embedded default: database, blobs, broker"
    )
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default sqlite under data_dir"
    )
    blob_url: str | None = Field(
        None, description="file:///path or s3://bucket[/prefix]; default a directory under data_dir"
    )
    s3_endpoint_url: str | None = Field(
        None, description="S3-compatible endpoint (MinIO, SeaweedFS, moto)"
    )
    s3_region: str = "us-east-1"
    blob_fsync: bool = Field(
        True,
        description="Make new local blobs durable (one syncfs a batch) before their records commit",
    )
    admin_key: str | None = Field(
        None, description="Accepted as a key with the admin scope when set"
    )
    key_cache_s: float = Field(
        2.0,
        ge=0,
        description="A key is read from the database again at most this long after its last "
        "read (REST, gRPC calls, open gRPC streams): a key revoked past the server is refused "
        "within this time, one revoked through it at once; 0 reads every key every time",
    )
    auto_migrate: bool | None = Field(
        None, description="Apply migrations at start; default on for SQLite"
    )

    broker_url: str | None = Field(
        None,
        description=(
            "Celery broker: redis://host:6379/0 in production; default a folder under data_dir"
        ),
    )
    worker_queue: str = Field("curiosity", description="Celery queue the training jobs go to")
    job_heartbeat_s: float = Field(
        5.0, description="How often a running job's worker renews its lease"
    )
    job_lease_s: float = Field(
        60.0, description="A running job whose heartbeat is older is re-queued"
    )
    job_resend_s: float = Field(
        300.0, description="A queued job unclaimed this long is sent to the broker again"
    )
    reaper_interval_s: float = Field(10.0, description="How often the reaper looks for stale jobs")
    start_worker: bool = Field(
        True, description="`curiosity serve` starts one worker process beside the API"
    )
    local_workers: int = Field(
        1, ge=1, le=8, description="Worker processes `curiosity serve` starts (start_worker)"
    )
    loader_workers: int = Field(
        1,
        ge=0,
        le=16,
        description=(
            "Processes that fetch and decode a training job's images (0: in the training process)"
        ),
    )
    loader_cache_mb: int = Field(
        256, ge=0, description="Decoded training images kept per job, across its loader processes"
    )
    loader_page: int = Field(
        1000,
        ge=1,
        description="Snapshot records read per query when a training job indexes its data",
    )
    rank_address: str | None = Field(
        None,
        description=(
            "Address the other ranks of a data-parallel job reach this worker at "
            "(default: its host name)"
        ),
    )
    rank_wait_s: float = Field(
        120.0, description="How long rank 0 waits for every rank of a data-parallel job to join"
    )
    transfer_set: Path | None = Field(
        None,
        description="A transfer set built by `curiosity transfer build`: every evaluated model is "
        "also measured on it (metrics.transfer); unset, the evaluation skips it",
    )
    train_threads: int = Field(
        0,
        ge=0,
        le=256,
        description="Torch threads a training job (each rank of one) uses; 0: its preset's",
    )

    model_refresh_s: float = Field(
        2.0, description="How often an API process checks which model is promoted"
    )
    onnx_threads: int = Field(0, description="ONNX Runtime threads per session; 0: one per core")
    embed_max_images: int = Field(64, description="Most images in one /embed request")
    embed_max_batch: int = Field(
        8, description="Most images one batched ONNX Runtime call runs together"
    )
    embed_max_wait_ms: float = Field(
        0.0,
        ge=0,
        description=(
            "Longest an /embed batch waits for more requests; 0: runs with those already waiting"
        ),
    )
    max_k: int = Field(100, description="Largest k of /retrieve")
    ann_threshold: int = Field(
        50_000, description="Galleries this large or larger use an IVF (approximate) index"
    )
    ann_nprobe: int = Field(
        0, description="IVF lists searched per query; 0: tuned at build for ann_recall"
    )
    ann_recall: float = Field(
        0.95, description="Recall@10 the tuned nprobe reaches on the gallery's own vectors"
    )
    gallery_settle_s: float = Field(
        2.0,
        description=(
            "The gallery takes in records received at least this long ago (one that "
            "commits late is not skipped)"
        ),
    )

    host: str = "127.0.0.1"
    port: int = 8000
    grpc_port: int = 50051

    log_format: str = Field(
        "text", pattern="^(text|json)$", description="text, or json: one JSON object a line"
    )
    log_level: str = Field(
        "INFO",
        description="Level of the service's own loggers (libraries' chatter stays at WARNING)",
    )
    access_log: bool = Field(
        False, description="Log one line per HTTP request (method, path, status, time, request_id)"
    )
    worker_probe_file: Path | None = Field(
        None,
        description=(
            "A worker touches this file every worker_probe_s, also while a job trains "
            "(health checks)"
        ),
    )
    worker_probe_s: float = Field(
        10.0, description="How often the worker touches worker_probe_file"
    )

    # what the command-line clients (`curiosity jobs`, `train`, `models`, `keys --server`, `study`,
    # `robot`) talk to; the service itself reads neither
    server: str = Field(
        "http://127.0.0.1:8000", description="API base URL of the command-line clients"
    )
    key: str | None = Field(None, description="API key the command-line clients send")

    # bounds on input
    max_body_bytes: int = 32 * 1024 * 1024
    max_image_bytes: int = 8 * 1024 * 1024
    max_image_pixels: int = 4096 * 4096
    max_images_per_record: int = 32
    max_meta_bytes: int = 8 * 1024
    max_meta_depth: int = Field(16, description="Deepest nesting of objects and arrays in `meta`")
    min_poke_points: int = 3
    max_poke_points: int = 10_000
    max_page_size: int = 500
    grpc_max_message_bytes: int = 16 * 1024 * 1024
    grpc_max_stream_bytes: int = 8 * 1024 * 1024 * 1024
    grpc_stream_window: int = Field(
        256, description="Records of one gRPC stream in flight before acks"
    )
    ingest_batch_records: int = Field(64, description="Most records committed together")
    ingest_linger_ms: float = Field(
        2.0, description="How long a free store process waits for more records to commit with"
    )
    ingest_processes: int = Field(
        2,
        description="Store processes that check and commit records (group_commit.py); 0: a thread",
    )
    max_inference_pixels: int = Field(
        1920 * 1080,
        description="Most pixels in an /embed, /retrieve or /graspmap image (413 before decoding)",
    )
    max_request_pixels: int = Field(
        16 * 1920 * 1080,
        description=(
            "Most pixels of all the images of one /embed request together (413 before decoding)"
        ),
    )
    max_queued_jobs_per_key: int = Field(
        32,
        description=(
            "Jobs a key may have queued or running at once, a study's each (429 past it; "
            "a default study is 21)"
        ),
    )
    header_timeout_s: float = Field(
        10.0, description="A connection that takes longer to send a request's headers is closed"
    )
    body_timeout_s: float = Field(
        60.0, description="A request whose body takes longer to arrive is answered 408 and closed"
    )
    grpc_idle_timeout_s: float = Field(
        120.0,
        gt=0,
        description="An Ingest stream that sends no record this long is ended (DEADLINE_EXCEEDED), "
        "and a gRPC connection with no call this long is closed",
    )
    min_free_bytes: int = Field(
        256 * 1024 * 1024,
        description="/readyz is not ready when the data dir's file system has less free space",
    )
    metrics_require_key: bool = Field(
        False, description="GET /metrics needs a key (any scope) when set"
    )
    export_shard_mb: float = Field(
        64.0,
        gt=0,
        description="An export's file (parquet file, tar shard) ends once it passes this size; an "
        "export job's download holds one file in memory",
    )
    mlflow_tracking_uri: str | None = Field(
        None,
        description=(
            "Log every training job to this MLflow tracking store (the `tracking` extra); "
            "off when unset"
        ),
    )
    mlflow_experiment: str = Field(
        "curiosity", description="The MLflow experiment training jobs are logged under"
    )
    mlflow_artifact_uri: str | None = Field(
        None,
        description="Where an experiment the workers create keeps its runs' artifacts; default: an "
        "http(s) tracking server's own store, else mlruns under data_dir (never the worker's "
        "working directory)",
    )

    def resolved_mlflow_artifact_uri(self) -> str | None:
        uri = self.mlflow_tracking_uri or ""
        if self.mlflow_artifact_uri or uri.startswith(("http://", "https://")):
            return self.mlflow_artifact_uri
        return (self.data_dir / "mlruns").resolve().as_uri()

    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'curiosity.db').resolve()}"

    def resolved_blob_url(self) -> str:
        return self.blob_url or f"file://{(self.data_dir / 'blobs').resolve()}"

    def resolved_broker_url(self) -> str:
        # a host for kombu to read (the folder transport uses none): without one it
        # warns at every connection
        return self.broker_url or "filesystem://localhost/"

    def broker_folder(self):
        return (self.data_dir / "broker").resolve()

    def should_migrate(self) -> bool:
        if self.auto_migrate is not None:
            return self.auto_migrate
        return self.resolved_database_url().startswith("sqlite")


@lru_cache
def get_settings() -> Settings:
    return Settings()
