"""Storage faults on PostgreSQL + S3, as on the embedded default: the database or the S3 server
going away (a TCP proxy between the server and each, cut and restored: the real services go on
for everyone else) is 503 problem+json (gRPC UNAVAILABLE) with no host, path or exception text,
nothing is half-stored, what was acknowledged is stored once, and the same records are taken when
the service is back. No row ever points at a blob that is not there; blobs written for records
that never committed are orphans that `curiosity blobs sweep` removes."""

import time
from urllib.parse import urlparse

import grpc
import httpx
import psycopg
import pytest

from tests.conftest import S3_ENV
from tests.service.interactions.test_faults import stream_until_broken, tiny_grasp
from tests.support import (
    ADMIN_KEY,
    NO_WORKER,
    Proxy,
    Server,
    grpc_stream,
    png,
    record,
    rest_post,
    to_proto,
)

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def remote(tmp_path_factory, pg_database, s3_bucket, s3_endpoint):
    """A server on PostgreSQL and S3, each reached through a proxy the tests can cut."""
    pg, s3 = urlparse(pg_database), urlparse(s3_endpoint)
    pg_proxy, s3_proxy = Proxy(pg.hostname, pg.port or 5432), Proxy(s3.hostname, s3.port)
    direct = {
        "CURIOSITY_DATABASE_URL": pg_database,
        "CURIOSITY_BLOB_URL": f"s3://{s3_bucket}/blobs",
        "CURIOSITY_S3_ENDPOINT_URL": s3_endpoint,
        **S3_ENV,
    }
    from curiosity.service.storage.db import upgrade

    upgrade(pg_database)  # what `curiosity db upgrade` runs
    proxied = {
        **direct,
        "CURIOSITY_DATABASE_URL": pg_database.replace(f":{pg.port or 5432}/", f":{pg_proxy.port}/"),
        "CURIOSITY_S3_ENDPOINT_URL": f"http://127.0.0.1:{s3_proxy.port}",
    }
    assert proxied["CURIOSITY_DATABASE_URL"] != pg_database
    srv = Server(tmp_path_factory.mktemp("remote"), {**NO_WORKER, **proxied}).start()
    srv.pg_proxy, srv.s3_proxy, srv.direct = pg_proxy, s3_proxy, direct
    with httpx.Client(base_url=srv.url, timeout=600) as c:  # once the store processes have started
        assert rest_post(c, *record("grasp", seed=0)).status_code == 201
    yield srv
    srv.stop()
    pg_proxy.close()
    s3_proxy.close()


@pytest.fixture
def remote_blobs(remote):
    from curiosity.service.storage.blobs import S3BlobStore

    bucket, _, prefix = remote.direct["CURIOSITY_BLOB_URL"].removeprefix("s3://").partition("/")
    return S3BlobStore(bucket, prefix, endpoint_url=remote.direct["CURIOSITY_S3_ENDPOINT_URL"])


def client(remote) -> httpx.Client:
    return httpx.Client(
        base_url=remote.url, timeout=300
    )  # a write to an S3 that is down takes its retries


def stored(remote, interaction_id: str) -> int:
    """Rows of this record in the database, read past the proxy."""
    with psycopg.connect(remote.direct["CURIOSITY_DATABASE_URL"]) as conn:
        return conn.execute(
            "SELECT count(*) FROM interactions WHERE id = %s", (interaction_id,)
        ).fetchone()[0]


def links(remote) -> list[tuple[str, str]]:
    """(interaction id, sha256) of every stored image link."""
    with psycopg.connect(remote.direct["CURIOSITY_DATABASE_URL"]) as conn:
        return conn.execute(
            "SELECT i.id, l.sha256 FROM interactions i JOIN interaction_images l "
            "ON l.interaction_seq = i.seq"
        ).fetchall()


def sweep(remote, dry_run: bool = False) -> list[str]:
    """`curiosity blobs sweep --grace-s 0` on the server's database and bucket, past the proxies."""
    from curiosity.service.config import Settings
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.db import Database
    from curiosity.service.storage.sweep import sweep_orphans

    env = remote.direct
    settings = Settings(
        database_url=env["CURIOSITY_DATABASE_URL"],
        blob_url=env["CURIOSITY_BLOB_URL"],
        s3_endpoint_url=env["CURIOSITY_S3_ENDPOINT_URL"],
        auto_migrate=False,
    )
    db = Database(settings)
    try:
        with db.session() as session:
            return sweep_orphans(session, make_blob_store(settings), grace_s=0, dry_run=dry_run)
    finally:
        db.dispose()


def no_leak(remote, text: str) -> None:
    for word in (
        "Traceback",
        "Errno",
        "OperationalError",
        "psycopg",
        "botocore",
        "Connection",
        "127.0.0.1",
        str(remote.pg_proxy.port),
        str(remote.s3_proxy.port),
        "s3://",
    ):
        assert word not in text, (word, text)


def assert_unavailable(remote, r: httpx.Response) -> None:
    assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json", r.text
    assert "unavailable" in r.json()["detail"], r.text
    no_leak(remote, r.text)


def wait_ready(remote, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while (r := httpx.get(remote.url + "/readyz", timeout=30)).status_code != 200:
        assert time.monotonic() < deadline, r.text
        time.sleep(0.2)


def client_port(r: httpx.Response) -> int:
    """The local port of the connection the answer came on (the same port: the same connection)."""
    return r.extensions["network_stream"].get_extra_info("client_addr")[1]


def test_the_database_down_is_503_and_the_record_is_taken_when_it_is_back(remote, remote_blobs):
    with client(remote) as c:
        assert rest_post(c, *record("grasp", seed=1)).status_code == 201
        key = c.post("/keys", json={"scopes": ["ingest"], "name": "robot"}, headers=AUTH).json()[
            "secret"
        ]
        rec, images = record("push", seed=2)
        # sent while the database is down and never again: nothing of them is stored, not even their
        # images (the transaction that holds them against the sweep comes before their write)
        orphan_rec, _ = record("views", seed=3)
        orphan_images = [("view", png(seed=7000 + k)) for k in range(3)]
        grpc_rec, _ = record("grasp", seed=5)
        grpc_images = [("image", png(seed=7005))]
        remote.pg_proxy.cut()
        try:
            r = rest_post(c, rec, images)
            assert_unavailable(remote, r)
            port = client_port(r)
            assert stored(remote, rec["id"]) == 0  # nothing of it
            assert_unavailable(remote, rest_post(c, orphan_rec, orphan_images))
            for _ in range(2):  # reads, a key looked up in the database: one connection all along
                r = c.get("/stats", headers=AUTH)
                assert_unavailable(remote, r)
                assert client_port(r) == port  # an error answer does not close it
                r = c.get(f"/interactions/{rec['id']}", headers={"Authorization": f"Bearer {key}"})
                assert_unavailable(remote, r)
                assert client_port(r) == port
            assert_unavailable(
                remote, rest_post(c, *record("grasp", seed=4), key=key)
            )  # a key the database keeps
            with pytest.raises(grpc.RpcError) as e:
                grpc_stream(remote.grpc_target, [to_proto(grpc_rec, grpc_images)])
            assert e.value.code() == grpc.StatusCode.UNAVAILABLE
            no_leak(remote, e.value.details())
            ready = c.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["database"] == "unreachable"
            assert ready.json()["checks"]["blobs"] == "ok"
            assert c.get("/metrics").status_code == 200  # the process's own figures, all the same
        finally:
            remote.pg_proxy.restore()
        wait_ready(remote)
        r = rest_post(
            c, rec, images
        )  # the client resends: taken now, and new (nothing was half-stored)
        assert r.status_code == 201 and r.json()["status"] == "created", r.text
        got = c.get(f"/interactions/{rec['id']}", headers={"Authorization": f"Bearer {key}"}).json()
        assert [i["role"] for i in got["images"]] == ["image_before", "image_after"]
    assert stored(remote, orphan_rec["id"]) == stored(remote, grpc_rec["id"]) == 0
    every = links(remote)
    assert all(remote_blobs.exists(sha) for _, sha in every)  # no row points at a missing blob
    from curiosity.service.storage.blobs import sha256_hex

    orphans = {sha256_hex(data) for _, data in orphan_images + grpc_images}
    assert not any(remote_blobs.exists(sha) for sha in orphans)
    for _, data in (
        orphan_images + grpc_images
    ):  # as if a store process died between their write and its commit
        remote_blobs.put(sha256_hex(data), data)
    assert (
        set(sweep(remote, dry_run=True)) == orphans
    )  # what `curiosity blobs sweep --grace-s 0` runs
    assert all(remote_blobs.exists(sha) for sha in orphans)
    assert set(sweep(remote)) == orphans
    assert not any(remote_blobs.exists(sha) for sha in orphans)
    assert all(remote_blobs.exists(sha) for _, sha in every)


def test_a_database_that_does_not_answer_is_503_within_seconds(remote):
    """A host that takes connections and answers nothing (libpq alone would wait forever)."""
    with client(remote) as c:
        remote.pg_proxy.cut(silent=True)
        try:
            start = time.monotonic()
            assert_unavailable(remote, c.get("/stats", headers=AUTH))
            assert time.monotonic() - start < 30
        finally:
            remote.pg_proxy.restore()
        wait_ready(remote)
        assert c.get("/stats", headers=AUTH).status_code == 200


def test_a_database_connection_dropped_mid_stream_loses_nothing(remote, remote_blobs):
    n = 600
    messages = [tiny_grasp(200_000 + k) for k in range(n)]
    for m in messages:
        m.robot_id = "pg-cut"
    acked: set[str] = set()

    def cut_midway(count):
        if count >= n // 3 and remote.pg_proxy.up:
            remote.pg_proxy.cut()

    try:
        assert not stream_until_broken(
            remote.grpc_target, messages, acked, cut_midway
        )  # UNAVAILABLE
    finally:
        remote.pg_proxy.restore()
    assert n // 3 <= len(acked) < n
    wait_ready(remote)
    for _ in range(3):  # the robot resends what was not acked (some may have committed unacked)
        if len(acked) == n:
            break
        stream_until_broken(remote.grpc_target, [m for m in messages if m.id not in acked], acked)
    assert len(acked) == n
    with client(remote) as c:
        assert c.get("/stats", headers=AUTH).json()["robots"]["pg-cut"] == n  # each once
    mine = [sha for i, sha in links(remote) if i in {m.id for m in messages}]
    assert len(mine) == n and all(remote_blobs.exists(sha) for sha in mine)


def test_the_blob_store_down_is_503_with_no_row_and_the_record_is_taken_when_it_is_back(
    remote, remote_blobs
):
    with client(remote) as c:
        rec, images = record("poke", seed=6)
        images = [("image", png(64, 48, seed=60_606))]
        remote.s3_proxy.cut()
        try:
            r = rest_post(c, rec, images)
            assert_unavailable(remote, r)
            assert (
                stored(remote, rec["id"]) == 0
            )  # no row for a record whose blobs were not written
            with pytest.raises(grpc.RpcError) as e:
                grpc_stream(remote.grpc_target, [to_proto(*record("grasp", seed=7))])
            assert e.value.code() == grpc.StatusCode.UNAVAILABLE
            no_leak(remote, e.value.details())
            sha = c.get("/interactions", params={"limit": 1}, headers=AUTH).json()["items"][0][
                "images"
            ][0]["sha256"]
            r = c.get(f"/blobs/{sha}", headers=AUTH)  # reading an image needs the store too
            assert_unavailable(remote, r)
            start = time.monotonic()
            ready = c.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["blobs"] == "unreachable"
            assert ready.json()["checks"]["database"] == "ok" and time.monotonic() - start < 10
            no_leak(remote, ready.text)
        finally:
            remote.s3_proxy.restore()
        wait_ready(remote)
        r = rest_post(c, rec, images)
        assert r.status_code == 201 and r.json()["status"] == "created", r.text
        assert c.get(f"/blobs/{sha}", headers=AUTH).status_code == 200
    assert all(remote_blobs.exists(sha) for _, sha in links(remote))


def test_the_blob_store_cut_mid_stream_loses_nothing(remote, remote_blobs):
    n = 300
    messages = [tiny_grasp(300_000 + k) for k in range(n)]
    for m in messages:
        m.robot_id = "s3-cut"
    acked: set[str] = set()

    def cut_midway(count):
        if count >= n // 3 and remote.s3_proxy.up:
            remote.s3_proxy.cut()

    try:
        assert not stream_until_broken(remote.grpc_target, messages, acked, cut_midway)
    finally:
        remote.s3_proxy.restore()
    assert n // 3 <= len(acked) < n
    wait_ready(remote)
    for _ in range(3):
        if len(acked) == n:
            break
        stream_until_broken(remote.grpc_target, [m for m in messages if m.id not in acked], acked)
    assert len(acked) == n
    with client(remote) as c:
        assert c.get("/stats", headers=AUTH).json()["robots"]["s3-cut"] == n
    mine = [sha for i, sha in links(remote) if i in {m.id for m in messages}]
    assert len(mine) == n and all(remote_blobs.exists(sha) for sha in mine)
