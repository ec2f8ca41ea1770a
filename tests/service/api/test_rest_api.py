"""REST beyond the shared contract: limits on bodies, keys and scopes, listing, concurrency."""

import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from curiosity.service.config import Settings
from tests.support import ADMIN_KEY, multipart, png, record, rest_post

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}


def cli(server, *args) -> str:
    env = {**os.environ, **server.env}
    out = subprocess.run(
        [sys.executable, "-m", "curiosity.cli", *args, "--data-dir", str(server.data_dir)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""


def test_body_over_the_limit_is_413(server):
    rec, _ = record("views", seed=1)
    big = [
        ("view", png(1024, 1024, seed=s)) for s in range(3)
    ]  # ~9 MB of noise, over the 4 MB limit
    before = server.client().get("/stats", headers=AUTH).json()
    with server.client() as c:
        r = rest_post(c, rec, big)
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"
    assert "limit" in r.json()["detail"]

    encoded = httpx.Request("POST", "http://x", files=multipart(rec, big))
    body = encoded.read()

    def chunked():  # no content-length: the limit is counted as the body streams
        for start in range(0, len(body), 65536):
            yield body[start : start + 65536]

    headers = {**AUTH, "content-type": encoded.headers["content-type"]}
    with server.client() as c:
        r = c.post("/interactions", content=chunked(), headers=headers)
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert server.client().get("/stats", headers=AUTH).json() == before


def test_not_multipart_is_415(server):
    with server.client() as c:
        r = c.post("/interactions", json={"id": "x"}, headers=AUTH)
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]


def test_record_part_missing(server):
    with server.client() as c:
        r = c.post("/interactions", files=[("image", ("a.png", png(), "image/png"))], headers=AUTH)
    assert r.status_code == 422 and "record" in r.json()["detail"]


def test_an_upload_without_a_key_gets_its_401_whole(server):
    # Answered before the upload is used, but not before it has arrived: a server that closes a
    # socket with request bytes unread resets it, and the reset can eat the answer (seen in CI).
    rec, _ = record("views", seed=2)
    upload = multipart(
        rec, [("view", png(900, 600, seed=s)) for s in range(2)]
    )  # ~3 MB, under the 4 MB limit
    before = server.client().get("/stats", headers=AUTH).json()
    for _ in range(15):
        with server.client() as c:
            r = c.post("/interactions", files=upload)
        assert r.status_code == 401 and "key" in r.json()["detail"].lower()
    assert server.client().get("/stats", headers=AUTH).json() == before


def test_keys_and_scopes(server):
    rec, images = record("grasp", seed=9001)
    with server.client() as c:
        assert rest_post(c, rec, images, key="x").status_code == 401
        assert c.get("/stats", headers={"Authorization": "Basic abc"}).status_code == 401
        r = c.post("/interactions", files=multipart(rec, images))
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/stats").status_code == 401
        assert c.get("/stats", headers={"Authorization": "Bearer nope"}).status_code == 401

        infer_only = cli(server, "keys", "create", "--scopes", "infer", "--name", "a viewer")
        r = rest_post(c, rec, images, key=infer_only)
        assert r.status_code == 403 and "ingest" in r.json()["detail"]

        robot = cli(server, "keys", "create", "--scopes", "ingest", "--name", "robot 7")
        assert rest_post(c, rec, images, key=robot).status_code == 201
        listing = subprocess.run(
            [
                sys.executable,
                "-m",
                "curiosity.cli",
                "keys",
                "list",
                "--data-dir",
                str(server.data_dir),
            ],
            env={**os.environ, **server.env},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert "robot 7" in listing and robot not in listing  # only hashes are kept
        key_id = [line.split("\t")[0] for line in listing.splitlines() if "robot 7" in line][0]
        # revoked in the database, past the server: refused once the server's key cache has read
        # the key again (at most CURIOSITY_KEY_CACHE_S after its last read)
        cli(server, "keys", "revoke", key_id)
        time.sleep(Settings.model_fields["key_cache_s"].default)
        assert rest_post(c, record("grasp", seed=9002)[0], images, key=robot).status_code == 401

        # health and metrics need no key
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").json()["ready"] is True
        metrics = c.get("/metrics").text
        assert 'curiosity_records_total{kind="grasp",status="created"}' in metrics


def new_key(server, *scopes: str) -> dict:
    with server.client() as admin:
        r = admin.post(
            "/keys", json={"scopes": list(scopes), "name": "revoked while connected"}, headers=AUTH
        )
    assert r.status_code == 201, r.text
    return r.json()


def revoke(server, key: dict) -> float:
    with server.client() as admin:
        admin.delete(f"/keys/{key['id']}", headers=AUTH).raise_for_status()
    return time.monotonic()


def test_a_key_revoked_while_its_connection_is_open_is_refused_on_the_next_request(server):
    """A key revoked through the server is refused from its next request on, even on a keep-alive
    connection and although the key was read a moment before: a GET, then an upload, which is
    refused before its body."""
    key = new_key(server, "ingest")
    bearer = {"Authorization": f"Bearer {key['secret']}"}
    with server.client() as robot:
        first = rest_post(robot, *record("grasp", seed=9100), key=key["secret"])
        assert first.status_code == 201
        connection = first.extensions["network_stream"].get_extra_info("client_addr")
        revoke(server, key)
        r = robot.get("/stats", headers=bearer)
        assert r.status_code == 401 and "revoked" in r.json()["detail"]
        assert (
            r.extensions["network_stream"].get_extra_info("client_addr") == connection
        )  # the same connection
        rec, images = record("grasp", seed=9101)
        assert rest_post(robot, rec, images, key=key["secret"]).status_code == 401
    assert server.client().get(f"/interactions/{rec['id']}", headers=AUTH).status_code == 404


def test_an_event_stream_ends_when_its_key_is_revoked(server):
    """A job's event stream reads its key again at each poll (every half second): revoked, the
    stream ends, and the client's next request is 401."""
    with server.client() as c:
        assert rest_post(c, *record("grasp", seed=9200)).status_code == 201
    key = new_key(server, "train")
    bearer = {"Authorization": f"Bearer {key['secret']}"}
    with server.client() as c:
        job = c.post(
            "/jobs/train", json={"tasks": ["grasp"], "stage1_iters": 1}, headers=bearer
        ).json()["job_id"]
        revoked_at = []
        threading.Timer(1.0, lambda: revoked_at.append(revoke(server, key))).start()
        with c.stream(
            "GET", f"/jobs/{job}/events", headers=bearer, timeout=httpx.Timeout(30, read=5)
        ) as events:
            assert events.status_code == 200
            lines = list(
                events.iter_lines()
            )  # no worker: the job stays queued, the stream would go on
        ended = time.monotonic() - revoked_at[0]
        assert "event: status" in lines and ended < 1.5, ended
        assert c.get(f"/jobs/{job}", headers=bearer).status_code == 401
        assert c.post(f"/jobs/{job}/cancel", headers=AUTH).json()["status"] == "canceled"


def test_listing_filters_and_cursor(server):
    robot = f"lister-{os.getpid()}"
    ids = []
    with server.client() as c:
        for k in range(7):
            kind = ["grasp", "push"][k % 2]
            rec, images = record(kind, seed=7000 + k)
            rec["robot_id"], rec["object_id"] = robot, f"{robot}-obj-{k % 3}"
            rec["captured_at"] = f"2026-12-0{k + 1}T00:00:00Z"
            assert rest_post(c, rec, images).status_code == 201
            ids.append(rec["id"])

        seen, cursor = [], None
        while True:
            page = c.get(
                "/interactions",
                params={"robot_id": robot, "limit": 3, **({"cursor": cursor} if cursor else {})},
                headers=AUTH,
            ).json()
            seen += [item["id"] for item in page["items"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert seen == ids

        def ids_for(**params):
            return [
                i["id"]
                for i in c.get(
                    "/interactions", params={"robot_id": robot, **params}, headers=AUTH
                ).json()["items"]
            ]

        assert ids_for(kind="push") == ids[1::2]
        assert ids_for(object_id=f"{robot}-obj-0") == ids[0::3]
        assert ids_for(since="2026-12-03T00:00:00Z", until="2026-12-05T00:00:00Z") == ids[2:4]
        assert c.get("/interactions", params={"kind": "lick"}, headers=AUTH).status_code == 422
        assert c.get("/interactions", params={"limit": 0}, headers=AUTH).status_code == 422
        assert c.get("/interactions", params={"limit": 100_000}, headers=AUTH).status_code == 422
        assert c.get("/interactions", params={"cursor": "abc"}, headers=AUTH).status_code == 422
        assert (
            c.get("/interactions", params={"since": "yesterday"}, headers=AUTH).status_code == 422
        )
        assert c.get("/interactions/not-there", headers=AUTH).status_code == 404
        assert c.get("/blobs/" + "0" * 64, headers=AUTH).status_code == 404

        stats = c.get("/stats", headers=AUTH).json()
        assert stats["robots"][robot] == 7 and stats["objects"][f"{robot}-obj-0"] == 3
        assert set(stats["counts"]) == {"grasp", "push", "poke", "views"}
        # a fleet's objects can be thousands: the top ones with the most
        # records, and how many in all
        top = c.get("/stats", params={"top": 1}, headers=AUTH).json()
        assert (
            top["objects"] == {f"{robot}-obj-0": 3}
            and top["objects_total"] == stats["objects_total"] >= 3
        )
        assert len(top["robots"]) == 1 and top["robots_total"] == len(stats["robots"])
        assert c.get("/stats", params={"top": 0}, headers=AUTH).status_code == 422


def test_concurrent_identical_posts_make_one_record(server):
    rec, images = record("views", seed=8000)
    before = server.client().get("/stats", headers=AUTH).json()["counts"]["views"]

    def post(_):
        with server.client() as c:
            return rest_post(c, rec, images).status_code

    with ThreadPoolExecutor(8) as pool:
        codes = list(pool.map(post, range(16)))
    assert sorted(codes) == [200] * 15 + [201]
    assert server.client().get("/stats", headers=AUTH).json()["counts"]["views"] == before + 1


def test_openapi_documents_the_routes(server):
    spec = server.client().get("/openapi.json").json()
    assert {"/interactions", "/interactions/{interaction_id}", "/blobs/{sha256}", "/stats"} <= set(
        spec["paths"]
    )


@pytest.mark.parametrize("path", ["/nowhere"])
def test_unknown_route_is_problem_json(server, path):
    r = server.client().get(path)
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
