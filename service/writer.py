"""Group commit: one writer thread stores what every transport submits, in batches.

Each durable commit costs a disk flush (SQLite's WAL with full sync, the blobs' barrier), so
records that arrive together, from concurrent REST requests or one gRPC stream, share one. A
caller gets its own outcome through a future once its batch is committed."""

import queue
import threading
from concurrent.futures import Future

from service.ingest import Outcome, Submission, ingest

_STOP = object()


class Writer:
    def __init__(self, db, blobs, max_batch: int = 64):
        self.db, self.blobs, self.max_batch = db, blobs, max_batch
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def submit(self, submission: Submission) -> "Future[Outcome]":
        """Queue a prepared submission; the future completes once it is stored (or refused)."""
        future: Future[Outcome] = Future()
        self._ensure_started()
        self._queue.put((submission, future))
        return future

    def _ensure_started(self) -> None:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="ingest-writer", daemon=True)
                self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            batch = [item]
            while len(batch) < self.max_batch:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    self._queue.put(_STOP)
                    break
                batch.append(item)
            try:
                with self.db.session() as session:
                    outcomes = ingest(session, self.blobs, [sub for sub, _ in batch])
            except Exception as e:  # a failed commit fails its batch; callers answer 5xx and robots resend
                for _, future in batch:
                    future.set_exception(e)
                continue
            for (_, future), outcome in zip(batch, outcomes):
                future.set_result(outcome)

    def close(self) -> None:
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout=30)
