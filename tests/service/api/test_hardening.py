"""No client can hurt the others: every bound is a named 4xx, heavy requests are refused
before they cost anything, slow clients are cut off, unauthenticated bodies are never read, and the
answers carry the headers a browser needs."""

import socket
import struct
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import pytest

from curiosity.v1 import inference_pb2 as ipb
from curiosity.v1 import inference_pb2_grpc as ipbg
from tests.support import ADMIN_KEY, NO_WORKER, Server, multipart, record, rest_post

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
PROBLEM = "application/problem+json"


def big_png(width: int, height: int) -> bytes:
    """A small PNG (a few KB) whose header says width x height: what the size check reads."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 10_000))
        + chunk(b"IEND", b"")
    )


@pytest.fixture(scope="module")
def hard(tmp_path_factory):
    """A server with short client time limits, room for two queued jobs per key and three camera
    frames of pixels a request."""
    env = {
        **NO_WORKER,
        "CURIOSITY_HEADER_TIMEOUT_S": "1",
        "CURIOSITY_BODY_TIMEOUT_S": "2",
        "CURIOSITY_MAX_QUEUED_JOBS_PER_KEY": "2",
        "CURIOSITY_MAX_REQUEST_PIXELS": str(3 * 1920 * 1080),
    }
    srv = Server(tmp_path_factory.mktemp("hard"), env).start()
    with srv.client() as client:
        for k in range(4):
            assert (
                rest_post(
                    client, *record(["grasp", "push", "poke", "views"][k], seed=k)
                ).status_code
                == 201
            )
    yield srv
    srv.stop()


def assert_problem(r: httpx.Response, status: int, word: str) -> None:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM and word in r.json()["detail"], r.text


# --- point 3: query parameters -----------------------------------------------------------------

QUERIES = [
    ("since=0001-01-01T00:00:00%2B01:00", "since"),  # its UTC is before year 1
    ("until=9999-12-31T23:59:59-01:00", "until"),  # after year 9999
    ("since=2026-01-01T00:00:00", "since"),  # no time zone
    ("cursor=99999999999999999999", "cursor"),  # past int64
    ("cursor=-1", "cursor"),
    ("limit=100000000000000000000000", "limit"),
]


@pytest.mark.parametrize("query,word", QUERIES, ids=[q for q, _ in QUERIES])
def test_query_parameters_out_of_range_are_named_422(hard, query, word):
    with hard.client() as client:
        assert_problem(client.get(f"/interactions?{query}", headers=AUTH), 422, word)


def test_event_cursor_past_int64_is_422(hard):
    with hard.client() as client:
        job = client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH).json()["job_id"]
        r = client.get(f"/jobs/{job}/events?after={2**64}", headers=AUTH)
        assert r.status_code == 422 and r.headers["content-type"] == PROBLEM
        client.post(f"/jobs/{job}/cancel", headers=AUTH)


# --- point 5: job bodies, jobs per key ---------------------------------------------------------

JOB_BODIES = [
    ({"stage1_iters": 1_000_000}, "stage1_iters"),
    ({"batch_size": 4096}, "batch_size"),
    ({"seed": 1e30}, "seed"),
    ({"seed": 2**40}, "seed"),
    ({"stage1_iters": "300"}, "stage1_iters"),  # a string is not an integer
    ({"stage2_cycles": 3.0}, "stage2_cycles"),
    ({"batch_size": True}, "batch_size"),
    ({"evaluate": "yes"}, "evaluate"),
    ({"checkpoint_every": 10**9}, "checkpoint_every"),
    ({"name": "x" * 500}, "name"),
    ({"grasp_angles": "both"}, "grasp_angles"),
    ({"grasp_symmetric": "yes"}, "grasp_symmetric"),  # a JSON boolean, not a string
    ({"head_only": ["identity"]}, "head_only"),  # identity has no head of its own
    ({"grasp_distill_steps": -1}, "grasp_distill_steps"),
]


@pytest.mark.parametrize(
    "body,word", JOB_BODIES, ids=[w + str(i) for i, (_, w) in enumerate(JOB_BODIES)]
)
def test_job_fields_are_bounded(hard, body, word):
    with hard.client() as client:
        assert_problem(client.post("/jobs/train", json=body, headers=AUTH), 422, word)


def cancel_queued(client: httpx.Client) -> None:
    for job in client.get("/jobs?status=queued&limit=500", headers=AUTH).json()["items"]:
        client.post(f"/jobs/{job['id']}/cancel", headers=AUTH)


def test_a_key_may_queue_only_so_many_jobs(hard):
    with hard.client() as client:
        cancel_queued(client)
        started = [
            client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH) for _ in range(2)
        ]
        assert [r.status_code for r in started] == [202, 202]
        r = client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH)
        assert_problem(r, 429, "queued")
        assert int(r.headers["retry-after"]) > 0
        client.post(f"/jobs/{started[0].json()['job_id']}/cancel", headers=AUTH)  # room again
        assert client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH).status_code == 202
        cancel_queued(client)


def test_a_studys_jobs_count_toward_the_keys_limit(hard):
    """A study queues one job per variant and seed, each counted: one that would pass the key's
    limit is refused whole (no job, no study), and its jobs leave less room for others."""
    with hard.client() as client:
        cancel_queued(client)
        jobs = lambda: {
            j["id"] for j in client.get("/jobs?limit=500", headers=AUTH).json()["items"]
        }  # noqa: E731
        before = jobs()
        study = {"variants": ["all_tasks", "identity_only"], "seeds": [0, 1], "stage1_iters": 1}
        r = client.post("/jobs/study", json=study, headers=AUTH)  # 4 jobs, the limit is 2
        assert_problem(r, 429, "the limit is 2 jobs a key")
        assert "needs 4 jobs" in r.json()["detail"] and int(r.headers["retry-after"]) > 0
        one = client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH)
        assert one.status_code == 202
        r = client.post(
            "/jobs/study", json=study | {"variants": ["identity_only"]}, headers=AUTH
        )  # 1 + 2 > 2
        assert_problem(r, 429, "this key has 1 jobs queued or running and this study needs 2")
        assert jobs() == before | {one.json()["job_id"]}  # nothing of either study was created
        r = client.post(
            "/jobs/study", json=study | {"variants": ["identity_only"], "seeds": [0]}, headers=AUTH
        )
        assert r.status_code == 202, r.text
        study_job = r.json()["jobs"]["identity_only/seed0"]
        assert client.get(f"/jobs/{study_job}", headers=AUTH).json()["status"] == "queued"
        assert_problem(
            client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH), 429, "has 2 jobs"
        )
        client.post(f"/jobs/{study_job}/cancel", headers=AUTH)  # its room comes back
        assert client.post("/jobs/train", json={"stage1_iters": 1}, headers=AUTH).status_code == 202
        cancel_queued(client)


def test_requests_at_once_cannot_pass_the_limit_together(tmp_path, backend_env):
    """The count and the insert are one transaction, locked per key on PostgreSQL (SQLite's writes
    are one at a time): of many requests at once, exactly the limit's worth is accepted."""
    srv = Server(
        tmp_path, {**NO_WORKER, "CURIOSITY_MAX_QUEUED_JOBS_PER_KEY": "3", **backend_env}
    ).start()
    try:
        with srv.client() as client:
            assert rest_post(client, *record("grasp", seed=5)).status_code == 201
            cancel_queued(client)

            def start(_):
                with srv.client() as c:
                    return c.post(
                        "/jobs/train", json={"tasks": ["grasp"], "stage1_iters": 1}, headers=AUTH
                    ).status_code

            with ThreadPoolExecutor(12) as pool:
                statuses = sorted(pool.map(start, range(12)))
            assert statuses == [202] * 3 + [429] * 9
            assert len(client.get("/jobs?status=queued", headers=AUTH).json()["items"]) == 3
            cancel_queued(client)
    finally:
        srv.stop()


# --- point 5: auth before body, slow clients -----------------------------------------------------


def test_no_key_is_401_before_the_body_is_read(hard):
    with hard.client() as client:
        assert_problem(
            client.post(
                "/jobs/train", content=b"{not json", headers={"content-type": "application/json"}
            ),
            401,
            "key",
        )
    # 11 MB announced, 1 KB sent: the answer comes without the rest
    with socket.create_connection(("127.0.0.1", hard.port), timeout=10) as s:
        s.sendall(
            b"POST /jobs/train HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
            b"content-length: 11000000\r\n\r\n" + b"[" * 1024
        )
        answer = s.recv(4096)
    assert answer.startswith(b"HTTP/1.1 401") and b"problem+json" in answer


# Two Authorization headers: a valid key and another, either way round, or the same one twice.
TWO_KEYS = [
    (AUTH["Authorization"], "Bearer not-a-key"),
    ("Bearer not-a-key", AUTH["Authorization"]),
    (AUTH["Authorization"], AUTH["Authorization"]),
]


@pytest.mark.parametrize("keys", TWO_KEYS, ids=["valid first", "valid last", "the same twice"])
def test_more_than_one_authorization_header_is_400(hard, keys):
    """Which key is meant is not guessed (a header mapping keeps the first or the last), with a
    body or without one; a record sent so is not stored."""
    headers = [("Authorization", key) for key in keys]
    rec, images = record("grasp", seed=7000 + TWO_KEYS.index(keys))
    with hard.client() as client:
        assert_problem(client.get("/stats", headers=headers), 400, "Authorization")
        assert_problem(client.get("/healthz", headers=headers), 400, "Authorization")
        assert_problem(
            client.post("/interactions", files=multipart(rec, images), headers=headers),
            400,
            "Authorization",
        )
        assert client.get(f"/interactions/{rec['id']}", headers=AUTH).status_code == 404
        assert rest_post(client, rec, images).status_code == 201  # one header: stored


def _closed_within(s: socket.socket, seconds: float) -> tuple[float, bytes]:
    start, got = time.monotonic(), b""
    s.settimeout(seconds)
    while True:
        chunk = s.recv(4096)
        if not chunk:
            return time.monotonic() - start, got
        got += chunk


def test_slow_headers_and_slow_bodies_are_cut_off(hard):
    slow_headers = socket.create_connection(("127.0.0.1", hard.port))
    slow_headers.sendall(b"GET /stats HTTP/1.1\r\nhost: x\r\n")  # and never the blank line
    silent = socket.create_connection(("127.0.0.1", hard.port))  # sends nothing at all
    slow_body = socket.create_connection(("127.0.0.1", hard.port))
    rec, images = record("grasp", seed=77)
    slow_body.sendall(
        f"POST /interactions HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {ADMIN_KEY}\r\n"
        "content-type: multipart/form-data; boundary=b\r\ncontent-length: 5000\r\n\r\n".encode()
        + b"--b\r\n"
    )
    for s, limit in ((slow_headers, 1), (silent, 1), (slow_body, 2)):
        took, answer = _closed_within(s, limit + 5)
        assert took < limit + 3 and answer.split(b"\r\n")[0].endswith(b"408 Request Timeout"), (
            answer[:200]
        )
        s.close()
    with hard.client() as client:  # and the server serves everyone else
        assert client.get("/stats", headers=AUTH).status_code == 200


# --- point 5: inference pixel limit ------------------------------------------------------------


def test_inference_images_over_the_pixel_limit_are_413_before_decoding(hard):
    huge = big_png(4096, 4096)  # 10 KB on the wire, 16.7 M pixels
    with hard.client() as client:
        start = time.monotonic()
        r = client.post("/graspmap", files=[("image", ("a.png", huge, "image/png"))], headers=AUTH)
        assert_problem(r, 413, "pixels")
        r = client.post(
            "/embed",
            files=[("image", (f"{i}.png", huge, "image/png")) for i in range(64)],
            headers=AUTH,
        )
        assert_problem(r, 413, "pixels")
        assert time.monotonic() - start < 5
    with grpc.insecure_channel(hard.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as e:
            ipbg.InferenceServiceStub(channel).GraspMap(
                ipb.GraspMapRequest(image=huge), metadata=[("authorization", f"Bearer {ADMIN_KEY}")]
            )
        assert (
            e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "pixels" in e.value.details()
        )


def test_embed_bounds_the_pixels_of_a_whole_request(hard):
    """Each image within the per-image limit, but four camera frames where a request may have three:
    413 naming the request's limit, before anything is decoded; three get as far as the model."""
    frame = big_png(1920, 1080)
    parts = lambda n: [("image", (f"{i}.png", frame, "image/png")) for i in range(n)]  # noqa: E731
    with hard.client() as client:
        r = client.post("/embed", files=parts(4), headers=AUTH)
        assert_problem(r, 413, f"over the limit of {3 * 1920 * 1080} pixels a request")
        assert r.json()["errors"][0]["field"] == "images"
        assert_problem(
            client.post("/embed", files=parts(3), headers=AUTH), 503, "no model"
        )  # no model promoted here
    md = [("authorization", f"Bearer {ADMIN_KEY}")]
    with grpc.insecure_channel(hard.grpc_target) as channel:
        stub = ipbg.InferenceServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            stub.Embed(ipb.EmbedRequest(images=[frame] * 4), metadata=md, timeout=30)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert f"over the limit of {3 * 1920 * 1080} pixels a request" in e.value.details()
        with pytest.raises(grpc.RpcError) as e:
            stub.Embed(ipb.EmbedRequest(images=[frame] * 3), metadata=md, timeout=30)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE


# --- point 7: headers ----------------------------------------------------------------------------


def test_dashboard_and_blob_headers(hard):
    with hard.client() as client:
        page = client.get("/")
        csp = page.headers["content-security-policy"]
        assert (
            "script-src 'self'" in csp
            and "unsafe-inline" not in csp
            and "frame-ancestors 'none'" in csp
        )
        assert (
            page.headers["x-frame-options"] == "DENY"
            and page.headers["referrer-policy"] == "no-referrer"
        )
        rec, images = record("grasp", seed=88)
        rest_post(client, rec, images)
        sha = client.get(f"/interactions/{rec['id']}", headers=AUTH).json()["images"][0]["sha256"]
        blob = client.get(f"/blobs/{sha}", headers=AUTH)
        assert (
            blob.headers["content-type"] == "image/png"
            and blob.headers["x-content-type-options"] == "nosniff"
        )
        assert client.get("/metrics").status_code == 200  # open by default


def test_metrics_can_require_a_key(tmp_path):
    srv = Server(tmp_path, {**NO_WORKER, "CURIOSITY_METRICS_REQUIRE_KEY": "true"}).start()
    try:
        with srv.client() as client:
            assert_problem(client.get("/metrics"), 401, "key")
            assert client.get("/metrics", headers=AUTH).status_code == 200
    finally:
        srv.stop()


# --- point 6: readiness sees free space -----------------------------------------------------------


def test_readyz_is_not_ready_under_the_free_space_threshold(tmp_path):
    srv = Server(tmp_path, {**NO_WORKER, "CURIOSITY_MIN_FREE_BYTES": str(2**60)}).start()
    try:
        r = httpx.get(srv.url + "/readyz")
        assert r.status_code == 503 and r.json()["checks"]["disk"].endswith("MiB needed")
        assert str(tmp_path) not in r.text
    finally:
        srv.stop()
