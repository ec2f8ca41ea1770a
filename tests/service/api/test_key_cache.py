"""The process's key cache, on the REST app in this process (TestClient, SQLite in a temporary
folder, no worker): a key read less than CURIOSITY_KEY_CACHE_S ago costs no database read; one
revoked in the database past the server is refused once that time is up, one revoked through the
server at once."""

import time
from contextlib import ExitStack, contextmanager

import pytest
from fastapi.testclient import TestClient

from curiosity.service.api.app import create_app
from curiosity.service.config import Settings
from curiosity.service.errors import Unauthorized
from curiosity.service.keys import KeyCache, create_key, revoke_key
from curiosity.service.storage.db import Database
from tests.support import ADMIN_KEY

ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}
TTL_S = 0.5


@pytest.fixture
def make_client(tmp_path):
    with ExitStack() as opened:

        def make(ttl_s: float) -> TestClient:
            settings = Settings(
                data_dir=tmp_path / f"ttl{ttl_s}",
                admin_key=ADMIN_KEY,
                ingest_processes=0,
                start_worker=False,
                key_cache_s=ttl_s,
            )
            app = create_app(settings)
            opened.callback(app.state.db.dispose)
            opened.callback(app.state.store.close)
            return opened.enter_context(TestClient(app))  # its lifespan ends first

        yield make


def new_key(client: TestClient) -> tuple[int, dict]:
    r = client.post("/keys", json={"scopes": ["ingest"], "name": "robot"}, headers=ADMIN)
    assert r.status_code == 201, r.text
    return r.json()["id"], {"Authorization": f"Bearer {r.json()['secret']}"}


def revoke_past_the_server(client: TestClient, key_id: int) -> None:
    with client.app.state.db.session() as session:
        revoke_key(session, key_id=key_id)


def test_a_key_revoked_in_the_database_is_refused_once_the_cache_time_is_up(make_client):
    client = make_client(TTL_S)
    key_id, robot = new_key(client)
    assert client.get("/stats", headers=robot).status_code == 200  # read, and kept
    revoke_past_the_server(client, key_id)
    assert client.get("/stats", headers=robot).status_code == 200  # from the cache
    time.sleep(TTL_S)
    r = client.get("/stats", headers=robot)
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


def test_a_key_revoked_through_the_server_is_refused_at_once(make_client):
    client = make_client(TTL_S)
    key_id, robot = new_key(client)
    assert client.get("/stats", headers=robot).status_code == 200
    assert client.delete(f"/keys/{key_id}", headers=ADMIN).status_code == 200
    assert client.get("/stats", headers=robot).status_code == 401


def test_no_cache_time_reads_every_key_every_time(make_client):
    client = make_client(0.0)
    key_id, robot = new_key(client)
    assert client.get("/stats", headers=robot).status_code == 200
    revoke_past_the_server(client, key_id)
    assert client.get("/stats", headers=robot).status_code == 401


def test_a_read_that_a_revocation_overtook_is_not_kept(tmp_path):
    """A lookup that read the key just before a revocation through this process committed answers
    what it read (the request began before the revocation) but keeps nothing: otherwise the revoked
    key would be let in from memory for another CURIOSITY_KEY_CACHE_S."""
    db = Database(Settings(data_dir=tmp_path))
    with db.session() as session:
        row, secret = create_key(session, scopes=["ingest"])
    header = f"Bearer {secret}"
    cache = KeyCache(db, None, ttl_s=60.0)

    class RevokedRightAfterTheRead:
        @contextmanager
        def read(self):
            with db.read() as session:
                yield session  # the key is read here, not yet revoked
            with db.session() as session:
                revoke_key(session, key_id=row.id)
            cache.forget(row.id)

    cache.db = RevokedRightAfterTheRead()
    assert cache.lookup(header)[0].key_id == row.id
    assert cache.cached(header) is None
    cache.db = db
    with pytest.raises(Unauthorized):
        cache.lookup(header)
    db.dispose()
