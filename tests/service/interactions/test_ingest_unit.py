"""`ingest()` in this process, on a SQLite database and a blob folder: one outcome per record, in
order, and the fallback to one savepoint a record when the batch insert fails for a reason of its
records (an id another writer committed meanwhile, a record the database refuses), while a
storage fault fails the batch and stores nothing."""

import json

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from curiosity.service.config import Settings
from curiosity.service.interactions import ingest as ingest_module
from curiosity.service.interactions.ingest import ImagePart, Submission, ingest
from curiosity.service.storage.blobs import LocalBlobStore
from curiosity.service.storage.db import Database
from curiosity.service.storage.tables import Interaction
from tests.support import record


@pytest.fixture
def store(tmp_path):
    db = Database(Settings(data_dir=tmp_path))
    yield db, LocalBlobStore(tmp_path / "blobs", fsync=False)
    db.dispose()


def submission(rec: dict, images) -> Submission:
    """As the REST transport hands a record over: its JSON text still to parse, and its parts."""
    return Submission(
        record=None,
        record_json=json.dumps(rec),
        images=[ImagePart(role, data) for role, data in images],
    )


def statuses(store, *records) -> list[str]:
    return [o.status for o in ingest(*store, [submission(rec, images) for rec, images in records])]


def stored(store) -> int:
    with store[0].read() as session:
        return session.scalar(select(func.count()).select_from(Interaction))


def test_each_record_gets_its_own_outcome_in_order(store):
    a, b = record("grasp", seed=1), record("views", seed=2)
    bad = record("grasp", seed=3, u=10_000)  # outside its image
    assert statuses(store, a, bad, b) == ["created", "invalid", "created"]
    changed = ({**a[0], "meta": {"episode": 99}}, a[1])  # the same id, other content
    assert statuses(store, b, changed, a, a) == ["duplicate", "conflict", "duplicate", "duplicate"]
    assert stored(store) == 2


def test_an_id_committed_by_another_writer_meanwhile_is_a_replay_and_the_rest_go_in(
    store, monkeypatch
):
    raced, other = record("grasp", seed=1), record("grasp", seed=2)
    assert statuses(store, raced, other) == ["created", "created"]
    real = ingest_module._stored_hashes
    calls = []

    def not_yet_seen(
        session, ids
    ):  # the first look misses what the other writer commits just after it
        calls.append(ids)
        return {} if len(calls) == 1 else real(session, ids)

    monkeypatch.setattr(ingest_module, "_stored_hashes", not_yet_seen)
    fresh = [record("poke", seed=s) for s in (3, 4)]
    conflicting = ({**other[0], "meta": {"episode": 7}}, other[1])
    assert statuses(store, fresh[0], raced, conflicting, fresh[1]) == [
        "created",
        "duplicate",
        "conflict",
        "created",
    ]
    assert len(calls) > 1 and stored(store) == 4  # it fell back to one savepoint a record


def test_a_record_the_database_refuses_fails_alone(store, monkeypatch):
    refused = record("grasp", seed=5)
    real = ingest_module._insert_records

    def refusing(session, subs):
        if any(s.id == refused[0]["id"] for s in subs):
            raise ValueError("a value the database refuses")
        real(session, subs)

    monkeypatch.setattr(ingest_module, "_insert_records", refusing)
    outcomes = ingest(
        *store,
        [submission(*r) for r in (record("grasp", seed=6), refused, record("grasp", seed=7))],
    )
    assert [o.status for o in outcomes] == ["created", "invalid", "created"]
    assert (
        "nothing of it was stored" in outcomes[1].error.detail
        and "refuses" not in outcomes[1].error.detail
    )
    assert stored(store) == 2


def test_a_storage_fault_fails_the_batch_and_stores_nothing(store, monkeypatch):
    def disk_error(session, subs):
        raise OperationalError("INSERT", {}, Exception("disk I/O error"))

    monkeypatch.setattr(ingest_module, "_insert_records", disk_error)
    with pytest.raises(OperationalError):
        statuses(store, record("grasp", seed=8), record("grasp", seed=9))
    monkeypatch.undo()
    assert stored(store) == 0
    assert statuses(store, record("grasp", seed=8)) == ["created"]  # and the store works after it
