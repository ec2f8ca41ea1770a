"""Group commit in store processes: where every transport's records are checked and stored.

Each durable commit costs two flushes (SQLite's WAL with full sync, the blobs' barrier), and
checking the images, hashing and the inserts take most of a record's CPU: in the API process
they would share one interpreter lock with the event loop, and every transport would then use
about one core however many the machine has. So records are gathered, from concurrent REST
requests and gRPC streams alike, into chunks that store processes take in turn: each process
opens its own engine and blob store and stores a chunk with
`curiosity.service.interactions.ingest.ingest()` in one transaction. While the processes are busy
the next chunk gathers, so a busy service commits up to `ingest_batch_records` records at a time and
a quiet one each record at once. With `ingest_processes = 0` threads of the API process do the same
(for a machine with one core)."""

import asyncio
import ctypes
import gc
import logging
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING

from curiosity.service import metrics
from curiosity.service.config import Settings, get_settings
from curiosity.service.errors import Unavailable
from curiosity.service.interactions.ingest import Outcome, Submission, ingest
from curiosity.service.storage.faults import storage_problem

if TYPE_CHECKING:
    from curiosity.service.storage.blobs import BlobStore
    from curiosity.service.storage.db import Database

# what this process stores with: (Database, BlobStore)
_parts: "tuple[Database, BlobStore] | None" = None


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def _start(write_lock, parent: int) -> None:
    """In a store process: its own parts, and gone with the API process however that dies."""
    global _parts
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG (Linux)
    except (AttributeError, OSError):
        pass
    # PDEATHSIG follows the thread that started this process and misses a parent that died before
    # the prctl; a process left waiting on its queue's lock would stay forever, so it also looks
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="parent-watch").start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the API process decides when to stop
    # imported now, not by the first chunk
    from curiosity.service.interactions import wire  # noqa: F401
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.db import Database

    settings = get_settings().model_copy(update={"auto_migrate": False})  # the API process migrated
    _parts = (Database(settings, write_lock), make_blob_store(settings))
    # what the imports made lives as long as the process: out of every collection, and out of
    # the teardown's walk of the heap when the pool shuts down (half a second a process)
    gc.freeze()


def store_chunk(items: list[Submission | bytes]) -> list[Outcome]:
    """Check and store submissions and serialised `curiosity.v1.Record`s; an outcome each."""
    from curiosity.service.interactions.wire import from_wire

    assert _parts is not None, "set by _start in a store process (by StorePool for threads)"
    db, blobs = _parts
    submissions = [from_wire(item) if isinstance(item, bytes) else item for item in items]
    try:
        return ingest(db, blobs, submissions)
    except Exception as e:  # noqa: BLE001
        # a failure of the chunk, not of a record: named, without its text
        problem = storage_problem(e, "the record")
        if problem is None:
            logging.getLogger("curiosity.ingest").exception(
                "a chunk of %d records failed", len(items)
            )
            problem = Unavailable(
                "the record could not be stored (an internal error, logged): send it again"
            )
        raise problem from None


def _ready() -> bool:
    return _parts is not None


class StorePool:
    def __init__(self, settings: Settings, db, blobs):
        global _parts
        self.processes, self.chunk_records = (
            settings.ingest_processes,
            settings.ingest_batch_records,
        )
        self.parallel = max(1, self.processes)  # chunks being stored at once
        if self.processes == 0:
            _parts = (db, blobs)
        self._executor = self._start_executor()
        self.linger_s = settings.ingest_linger_ms / 1000
        self._gathering: list[tuple[Submission | bytes, asyncio.Future]] = []
        self._storing = 0
        self._timer: asyncio.TimerHandle | None = None

    def _start_executor(self) -> Executor:
        if self.processes == 0:
            return ThreadPoolExecutor(1, thread_name_prefix="store")
        # spawn, not fork: this process runs gRPC's and the event loop's threads. A lock of their
        # own: one that a killed process held would stay taken
        context = multiprocessing.get_context("spawn")
        executor = ProcessPoolExecutor(
            self.processes,
            mp_context=context,
            initializer=_start,
            initargs=(context.Lock(), os.getpid()),
        )
        for _ in range(self.processes):  # start them now, not on the first record
            executor.submit(_ready)
        return executor

    def submit(self, item: Submission | bytes) -> "asyncio.Future[Outcome]":
        """Queue a record (from the event loop); the future completes once it is committed or
        refused. If the chunk fails (the database is down), its futures raise: nothing of it
        was committed, and its callers answer 5xx or drop the stream, so that robots resend."""
        future = asyncio.get_running_loop().create_future()
        self._gathering.append((item, future))
        self._schedule()
        return future

    def _schedule(self) -> None:
        """A full chunk goes at once; otherwise a free process waits `linger` for more records:
        records that arrive while a chunk commits would else go one by one, a commit each."""
        while len(self._gathering) >= self.chunk_records:
            self._send()
        if self._gathering and self._storing < self.parallel and self._timer is None:
            self._timer = asyncio.get_running_loop().call_later(self.linger_s, self._flush)

    def _flush(self) -> None:
        self._timer = None
        while self._gathering and self._storing < self.parallel:
            self._send()

    def _send(self) -> None:
        chunk, self._gathering = (
            self._gathering[: self.chunk_records],
            self._gathering[self.chunk_records :],
        )
        self._storing += 1
        try:
            sent = self._executor.submit(store_chunk, [item for item, _ in chunk])
        except BrokenProcessPool:  # a store process died since the last chunk came back
            self._executor = self._start_executor()
            metrics.STORE_RESTARTS.inc()
            sent = self._executor.submit(store_chunk, [item for item, _ in chunk])
        done = asyncio.wrap_future(sent)
        done.add_done_callback(lambda d: self._stored(d, [f for _, f in chunk]))

    def _stored(self, done: "asyncio.Future[list[Outcome]]", futures: list[asyncio.Future]) -> None:
        self._storing -= 1
        error = done.exception() if not done.cancelled() else asyncio.CancelledError()
        if isinstance(error, BrokenProcessPool):
            # killed mid-chunk: its records may or may not be committed, and a resend is answered
            # either way (201, or 200 for a replay); the next chunk starts new processes
            error = Unavailable("a store process died while storing this record: send it again")
        if error is None:
            outcomes = done.result()
            metrics.count_records(outcomes)
        for n, future in enumerate(futures):
            if future.done():  # its caller went away
                continue
            if error is None:
                future.set_result(outcomes[n])
            else:
                future.set_exception(error)
        self._schedule()

    def close(self) -> None:
        self._executor.shutdown(wait=True)
