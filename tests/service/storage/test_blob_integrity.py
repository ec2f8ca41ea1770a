"""A stored blob is what its name says, on SQLite with a blob folder and on PostgreSQL with S3: a
blob whose bytes were changed behind the service's back is never served (500 "Blob corrupt"),
and is logged, counted and listed by /readyz; one that is gone is 404 "Blob missing", not a
retryable 503; the same bytes sent again by a robot repair either; `curiosity blobs verify`
finds both and the records that name them."""

import hashlib
import json
import os
import re

import pytest
from typer.testing import CliRunner

from curiosity.cli.main import app
from curiosity.service.storage.blobs import LocalBlobStore
from tests.support import AUTH, record, rest_post

pytestmark = pytest.mark.timeout(300)
PROBLEM = "application/problem+json"


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def corrupt(store, key: str) -> None:
    """One byte of the stored blob flipped, where it is stored (a disk's or an operator's doing)."""
    data = bytearray(store.read(key))
    data[len(data) // 2] ^= 0x01
    if isinstance(store, LocalBlobStore):
        store._path(key).write_bytes(bytes(data))
    else:
        store.client.put_object(Bucket=store.bucket, Key=store._key(key), Body=bytes(data))


def corrupt_reads(client) -> float:
    found = re.search(
        r"^curiosity_corrupt_blob_reads_total (\S+)$", client.get("/metrics").text, re.M
    )
    return float(found.group(1)) if found else 0.0


def test_a_corrupt_blob_is_never_served_and_the_robot_resending_repairs_it(server, blob_store):
    rec, images = record("grasp", seed=7001)
    key = sha(images[0][1])
    with server.client() as c:
        assert rest_post(c, rec, images).status_code == 201
        before = corrupt_reads(c)
        corrupt(blob_store, key)
        r = c.get(f"/blobs/{key}", headers=AUTH)
        assert r.status_code == 500 and r.headers["content-type"] == PROBLEM, r.text
        assert r.json()["title"] == "Blob corrupt" and key in r.json()["detail"]
        assert "immutable" not in r.headers.get("cache-control", "")
        assert corrupt_reads(c) == before + 1
        assert f"blob {key} is corrupt" in server.log_path.read_text()
        ready = c.get("/readyz").json()
        assert ready["ready"] and key in ready["checks"]["corrupt_blobs"]  # reported, not required

        assert (
            rest_post(c, rec, images).status_code == 200
        )  # the robot resends the record: a replay
        assert blob_store.read(key) == images[0][1]
        r = c.get(f"/blobs/{key}", headers=AUTH)
        assert r.status_code == 200 and r.content == images[0][1]
        assert key not in c.get("/readyz").json()["checks"]["corrupt_blobs"]


def test_a_missing_blob_is_404_blob_missing_and_a_record_with_its_image_restores_it(
    server, blob_store
):
    rec, images = record("push", seed=7002)
    key = sha(images[0][1])
    with server.client() as c:
        assert rest_post(c, rec, images).status_code == 201
        blob_store.delete(key)
        r = c.get(f"/blobs/{key}", headers=AUTH)
        assert r.status_code == 404 and r.headers["content-type"] == PROBLEM, r.text
        assert r.json()["title"] == "Blob missing" and key in r.json()["detail"]

        again, _ = record("push", seed=7002)  # another record of the same image
        assert rest_post(c, again, images).status_code == 201
        r = c.get(f"/blobs/{key}", headers=AUTH)
        assert r.status_code == 200 and r.content == images[0][1]


@pytest.fixture
def own_environment(monkeypatch):
    """The command puts its settings into the environment (for child processes): keep them from
    reaching the next test."""
    from curiosity.service.config import get_settings

    for name in [n for n in os.environ if n.startswith("CURIOSITY_")]:
        monkeypatch.delenv(name)
    yield
    for name in [n for n in os.environ if n.startswith("CURIOSITY_")]:
        del os.environ[name]
    get_settings.cache_clear()


def verify(server, *args: str) -> tuple[int, str, dict]:
    """`curiosity blobs verify` on the server's database and blob store: exit status, what it
    printed, its last line read as JSON."""
    result = CliRunner().invoke(
        app, ["blobs", "verify", "--data-dir", str(server.data_dir), *args], env=server.env
    )
    return result.exit_code, result.stdout, json.loads(result.stdout.strip().splitlines()[-1])


def test_blobs_verify_finds_corrupt_and_missing_blobs_and_the_records_naming_them(
    server, blob_store, own_environment
):
    sent = [record("grasp", seed=7100 + k) for k in range(3)]
    keys = [sha(images[0][1]) for _, images in sent]
    with server.client() as c:
        assert all(rest_post(c, rec, images).status_code == 201 for rec, images in sent)
        corrupt(blob_store, keys[0])
        blob_store.delete(keys[1])
        code, output, counts = verify(server)
        assert code == 1, output
        assert counts["corrupt"] == 1 and counts["missing"] == 1 and counts["records"] == 2, output
        assert counts["checked"] == counts["stored"] == counts["intact"] + 2 >= 3
        for (rec, _), key, problem in zip(sent, keys, ["corrupt", "missing"]):
            row = next(line for line in output.splitlines() if line.startswith(key))
            assert problem in row and f"record {rec['id']}" in row

        assert verify(server, "--sample", "2")[2]["checked"] == 2
        for rec, images in sent[:2]:  # the robot sends them again
            assert rest_post(c, rec, images).status_code == 200
    code, output, counts = verify(server)
    assert code == 0 and counts["corrupt"] == counts["missing"] == counts["records"] == 0, output
