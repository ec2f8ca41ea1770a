"""A job's lease: heartbeats in a thread while a worker runs it. The job row's heartbeat is what
the reaper reads (docs/design.md, "Jobs survive their workers"): a worker that stops beating is
presumed dead, and its job goes back to the queue."""

import logging
import threading

from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.storage.db import Database

log = logging.getLogger("curiosity.worker")


class LeaseLost(Exception):
    """Another worker holds the job now (this one was presumed dead): stop without writing."""


class Lease:
    """Heartbeats in a thread; the training loop reads `canceled` and `lost` (cheap, no I/O). Rank 0
    of a job (every job has one) renews the job row's lease; rank r > 0 of a data-parallel job its
    own row of job_ranks, which the last beat marks done when the rank ended well (`done`)."""

    def __init__(self, db: Database, job_id: str, worker: str, interval_s: float, rank: int = 0):
        self.db, self.job_id, self.worker, self.interval_s, self.rank = (
            db,
            job_id,
            worker,
            interval_s,
            rank,
        )
        self.canceled = self.lost = self.done = False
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
            if self.rank == 0:
                job = jobs.heartbeat(session, self.job_id, self.worker, **fields)
            else:  # progress and checkpoints are rank 0's to write
                job = jobs.rank_heartbeat(
                    session, self.job_id, self.rank, self.worker, done=self.done
                )
        if job is None:
            self.lost = True
        else:
            self.canceled = job.cancel_requested

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception:  # a missed beat is retried at the next interval
                log.exception("heartbeat failed for job %s", self.job_id)
            if self.lost:
                return
