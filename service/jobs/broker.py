"""The Celery client side: how the API (and the reaper) hand a job to the workers, by task name.

One configuration for both ends (workers/app.py builds its app from it). The broker only carries
job ids: the job table is the record of what must run (docs/design.md, "Jobs
survive their workers")."""

from functools import lru_cache

from celery import Celery

from curiosity.service.config import Settings

RUN_JOB = "curiosity.run_job"


def make_celery(settings: Settings) -> Celery:
    app = Celery("curiosity", set_as_current=False)
    url = settings.resolved_broker_url()
    options = {}
    if url.startswith("filesystem://"):
        # the embedded default: a folder that producers and consumers share, no server
        folder = settings.broker_folder()
        for sub in ("queue", "processed", "control"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        options = {
            "data_folder_in": str(folder / "queue"),
            "data_folder_out": str(folder / "queue"),
            "processed_folder": str(folder / "processed"),
            "store_processed": False,
            "control_folder": str(folder / "control"),
            # a folder is polled: every 0.1 s instead of kombu's 1 s, so that a job starts within
            # 0.1 s of its POST and a worker told to stop notices sooner (a listdir costs ~20 us)
            "polling_interval": 0.1,
        }
    app.conf.update(
        broker_url=url,
        broker_transport_options=options,
        broker_connection_retry_on_startup=True,
        task_default_queue=settings.worker_queue,
        task_acks_late=True,  # a task is acked when it ends, not when it starts
        task_reject_on_worker_lost=True,  # a killed worker's task goes back to the queue
        worker_prefetch_multiplier=1,  # a worker holds one job at a time
        task_ignore_result=True,  # results live in the job and model rows
        worker_hijack_root_logger=False,
        # the worker's timer thread sleeps at most this long: its stop waits for it (1 s by default)
        worker_timer_precision=0.1,
        task_serializer="json",
        accept_content=["json"],
    )
    return app


@lru_cache
def _client(url: str, folder: str, queue: str) -> Celery:
    """One Celery client per broker for the life of the process (keyed by value: Settings are
    not hashable); it connects lazily and is reused by every send."""
    return make_celery(Settings(broker_url=url, worker_queue=queue, data_dir=folder))


def send_job(settings: Settings, job_id: str, copies: int = 1) -> None:
    """The job's id to the workers, `copies` times (a data-parallel job: one message a rank)."""
    app = _client(settings.resolved_broker_url(), str(settings.data_dir), settings.worker_queue)
    for _ in range(copies):
        app.send_task(RUN_JOB, args=[job_id], queue=settings.worker_queue)
