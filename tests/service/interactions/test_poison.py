"""One bad record fails only itself: records of different robots share a commit chunk, and a record
that makes checking or inserting raise what no check names is answered alone (a 500 for that
record, INVALID on the gRPC stream) while its chunk-mates commit as if it were not there."""

import json

import pytest
from sqlalchemy import func, select

from curiosity.service.config import Settings
from curiosity.service.interactions.ingest import (
    CREATED,
    INVALID,
    ImagePart,
    Submission,
    check_submission,
    ingest,
)
from curiosity.service.storage.blobs import make_blob_store, sha256_hex
from curiosity.service.storage.db import Database
from curiosity.service.storage.tables import Blob, Interaction
from tests.support import png, record


@pytest.fixture(params=["sqlite", "postgres"])
def parts(request, tmp_path):
    url = (
        f"sqlite:///{tmp_path}/curiosity.db"
        if request.param == "sqlite"
        else request.getfixturevalue("pg_database")
    )
    settings = Settings(
        data_dir=tmp_path, database_url=url, auto_migrate=True, blob_url=f"file://{tmp_path}/blobs"
    )
    db = Database(settings)
    yield db, make_blob_store(settings)
    db.dispose()


def submission(seed: int, robot: str = "good-robot") -> Submission:
    rec, images = record(["grasp", "push", "poke", "views"][seed % 4], seed=seed)
    rec["robot_id"] = robot
    return Submission(
        record=None, record_json=json.dumps(rec), images=[ImagePart(r, d) for r, d in images]
    )


def poison_at_insert(seed: int) -> Submission:
    """Passes every check; the database then refuses its row (an integer past 64 bits)."""
    sub = check_submission(submission(seed, "poison-robot"))
    sub.row["angle_bin"] = 2**70
    return sub


def poison_at_check(seed: int) -> Submission:
    """Parsed, but hashing it raises (a value no JSON holds, as a bug in a
    check would let through)."""
    sub = submission(seed, "poison-robot")
    _, images = record("grasp", seed=seed)
    sub.record = check_submission(submission(seed)).record.model_copy(
        update={"meta": {"x": object()}}
    )
    sub.images = [ImagePart(r, png(seed=seed + 77)) for r, _ in images]
    return sub


def test_poison_among_valid_records_fails_alone(parts):
    db, blobs = parts
    valid = [submission(9000 + k) for k in range(6)]
    poisons = [poison_at_insert(9100), poison_at_check(9200)]
    chunk = valid[:2] + poisons[:1] + valid[2:4] + poisons[1:] + valid[4:]

    outcomes = ingest(db, blobs, chunk)

    assert [o.status for o in outcomes] == [CREATED] * 2 + [INVALID] + [CREATED] * 2 + [INVALID] + [
        CREATED
    ] * 2
    for o in (outcomes[2], outcomes[5]):
        assert o.error.status == 500 and o.error.field == "record"
        assert (
            "Overflow" not in o.error.detail and "object" not in o.error.detail
        )  # no exception text
    with db.read() as session:
        ids = set(
            session.scalars(select(Interaction.id).where(Interaction.id.in_([s.id for s in chunk])))
        )
        assert ids == {s.id for s in valid}
        poison_blobs = [sha256_hex(p.data) for s in poisons for p in s.images]
        assert (
            session.scalar(
                select(func.count()).select_from(Blob).where(Blob.sha256.in_(poison_blobs))
            )
            == 0
        )

    # sent again (as a client retrying would), the valid ones are replays and the
    # poison fails alone again
    resent = Submission(record=None, record_json=valid[0].record_json, images=valid[0].images)
    again = ingest(db, blobs, [resent, poison_at_insert(9100)])
    assert [o.status for o in again] == ["duplicate", INVALID]


def test_over_the_wire_poisons_sharing_chunks_with_valid_records(server):
    """Records that once made a store process raise (a time whose offset overflows, meta nested past
    the recursion limit), sent while another robot sends valid records into the same chunks."""
    from concurrent.futures import ThreadPoolExecutor

    from tests.support import ADMIN_KEY, rest_post

    def poison(k: int) -> str:
        rec, _ = record("grasp", seed=k)
        text = json.dumps(rec)
        if k % 2:
            return text.replace("2026-12-12T10:00:00Z", "9999-12-31T23:59:59-01:00")
        return text.replace(json.dumps(rec["meta"]), '{"x": ' + "[" * 5000 + "]" * 5000 + "}")

    def send(k: int) -> tuple[bool, int, str]:
        with server.client() as client:
            if k % 3 == 0:
                r = rest_post(client, poison(k), [("image", png(seed=20_000 + k))])
                return False, r.status_code, r.headers["content-type"]
            rec, images = record("grasp", seed=20_000 + k)
            rec["robot_id"] = "valid-robot"
            return True, rest_post(client, rec, images).status_code, ""

    with server.client() as client:
        before = (
            client.get("/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"})
            .json()["robots"]
            .get("valid-robot", 0)
        )
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(send, range(150)))
    assert {code for ok, code, _ in answers if ok} == {201}
    assert {(code, ctype) for ok, code, ctype in answers if not ok} == {
        (422, "application/problem+json")
    }
    with server.client() as client:
        after = client.get("/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}).json()[
            "robots"
        ]["valid-robot"]
    assert after - before == sum(ok for ok, _, _ in answers)
