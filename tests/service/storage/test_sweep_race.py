"""The orphan sweep beside ingest, on SQLite with a blob folder and on PostgreSQL with S3: a
record that was acknowledged has every image it names stored, whatever sweep runs beside it.
The two places where they race are each made to happen (a record landing while the sweep pauses
between its reference check and its delete; a whole sweep between a record's blob write and its
commit), then both run flat out for a few seconds."""

import json
import threading
import time

import pytest
from sqlalchemy import select

from curiosity.service.config import Settings
from curiosity.service.interactions.curation import delete_record
from curiosity.service.interactions.ingest import CREATED, ImagePart, Submission, ingest
from curiosity.service.storage.blobs import make_blob_store, sha256_hex
from curiosity.service.storage.db import Database
from curiosity.service.storage.sweep import sweep_orphans
from curiosity.service.storage.tables import InteractionImage
from tests.support import png, record

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def parts(backend_env, tmp_path_factory):
    """A database and blob store of the backend, used in this process as a store process does."""
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("data"),
        database_url=backend_env.get("CURIOSITY_DATABASE_URL"),
        blob_url=backend_env.get("CURIOSITY_BLOB_URL"),
        s3_endpoint_url=backend_env.get("CURIOSITY_S3_ENDPOINT_URL"),
    )
    db = Database(settings)  # SQLite is migrated here, PostgreSQL was by `curiosity db upgrade`
    yield db, make_blob_store(settings)
    db.dispose()


def send(db, blobs, seed: int) -> tuple[str, str]:
    """A new grasp record whose image is png(seed=seed), through ingest(): (its id, its status)."""
    rec, images = record("grasp", seed=seed)
    (outcome,) = ingest(
        db,
        blobs,
        [Submission(None, [ImagePart(r, d) for r, d in images], record_json=json.dumps(rec))],
    )
    return rec["id"], outcome.status


def orphan(db, blobs, seed: int) -> str:
    """An image whose only record was deleted (its row and its blob stay for the sweep); its key."""
    rec_id, status = send(db, blobs, seed)
    assert status == CREATED
    with db.session() as session:
        delete_record(session, rec_id)
    return sha256_hex(png(seed=seed))


def sweep(db, blobs, **kw) -> list[str]:
    with db.session() as session:
        return sweep_orphans(session, blobs, grace_s=0, **kw)


def test_a_record_landing_while_the_sweep_pauses_before_its_delete_keeps_its_image(parts):
    db, blobs = parts
    x = orphan(db, blobs, seed=1)
    landed = {}

    def land(doomed: list[str]) -> None:
        if x not in doomed:
            return
        writer = threading.Thread(target=lambda: landed.update(status=send(db, blobs, seed=1)[1]))
        writer.start()  # its blob write finds x there; its commit must wait for the sweep's
        writer.join(1.0)
        landed.update(waited=writer.is_alive(), writer=writer)

    removed = sweep(db, blobs, before_delete=land)
    landed["writer"].join(30)
    assert x in removed and landed["waited"] and landed["status"] == CREATED
    assert blobs.get(x) == png(seed=1)  # written again before the record committed
    assert x not in sweep(db, blobs)  # and kept from then on


class SweptAfterWrite:
    """A blob store after whose first batch write a sweep starts (and is given a second to end):
    a sweep landing between a record's blob write and its commit."""

    def __init__(self, db, blobs):
        self.db, self.blobs, self.removed, self.sweeper, self.waited = db, blobs, [], None, None

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        written = self.blobs.put_many(items)
        if self.sweeper is None:
            self.sweeper = threading.Thread(
                target=lambda: self.removed.extend(sweep(self.db, self.blobs))
            )
            self.sweeper.start()
            self.sweeper.join(1.0)
            self.waited = self.sweeper.is_alive()
        return written

    def __getattr__(self, name):
        return getattr(self.blobs, name)


def test_a_sweep_between_a_records_blob_write_and_its_commit_does_not_lose_its_image(parts):
    db, blobs = parts
    x = orphan(db, blobs, seed=2)
    racing = SweptAfterWrite(db, blobs)
    assert send(db, racing, seed=2)[1] == CREATED
    racing.sweeper.join(30)
    if db.url.startswith(
        "sqlite"
    ):  # the lock is taken after the write: the sweep removed x, the commit wrote it again
        assert not racing.waited and x in racing.removed
    else:  # the lock is held from before the write: the sweep waited for the commit, and kept x
        assert racing.waited and x not in racing.removed
    assert blobs.get(x) == png(seed=2)


def test_robots_and_sweeps_flat_out_for_seconds_lose_no_acknowledged_image(parts):
    """Two robots send records of eight images, each keeping its last one (older ones deleted, so
    images keep falling out of use and back in), while a sweep runs again and again."""
    db, blobs = parts
    stop, failures, removed, sent = threading.Event(), [], [], []

    def robot(n: int) -> None:
        live, k = [], 0
        while not stop.is_set():
            rec_id, status = send(db, blobs, seed=100 + (k * 3 + n) % 8)
            assert status == CREATED
            sent.append(rec_id)
            live.append(rec_id)
            if len(live) > 1:
                with db.session() as session:
                    delete_record(session, live.pop(0))
            k += 1

    def sweeper() -> None:
        while not stop.is_set():
            removed.extend(sweep(db, blobs))

    def guarded(work, *args):
        try:
            work(*args)
        except BaseException as e:  # noqa: BLE001  (a failure in a thread is the test's)
            failures.append(e)
            stop.set()

    threads = [threading.Thread(target=guarded, args=(robot, n)) for n in range(2)]
    threads.append(threading.Thread(target=guarded, args=(sweeper,)))
    for t in threads:
        t.start()
    time.sleep(3)  # and on until it did race, often (a loaded machine runs fewer rounds)
    deadline = time.monotonic() + 30
    while (
        (len(removed) < 5 or len(sent) < 20) and not stop.is_set() and time.monotonic() < deadline
    ):
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join(60)
    assert not failures, failures
    assert len(removed) >= 5 and len(sent) >= 20, (len(removed), len(sent))
    for final in (False, True):  # as the race left it, and after one more sweep
        if final:
            sweep(db, blobs)
        with db.read() as session:
            linked = set(session.scalars(select(InteractionImage.sha256)))
        assert linked and [key for key in linked if not blobs.exists(key)] == []
        assert all(blobs.get(key) for key in linked)
