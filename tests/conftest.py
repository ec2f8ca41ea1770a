"""Fixtures: the two backends (SQLite + a directory; PostgreSQL + a real S3 server on loopback),
each made fresh with a unique name and removed after."""

import os
import subprocess
import sys
import uuid

import psycopg
import pytest

from curiosity.cli.local import start_s3_server
from tests.support import NO_WORKER, Server

PG_ADMIN_URL = os.environ.get(
    "CURIOSITY_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"
)
S3_ENV = {
    "AWS_ACCESS_KEY_ID": "test",
    "AWS_SECRET_ACCESS_KEY": "test",
    "AWS_DEFAULT_REGION": "us-east-1",
}


CHROMIUM = "/usr/bin/chromium"
BROWSER_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-dev-shm-usage",
]


@pytest.fixture(scope="session")
def browser():
    """Debian's headless Chromium under Playwright's sync API, one per test process: the sync API
    holds the thread's event loop while it is open, so a second `sync_playwright()` in the same
    process would fail; every browser test shares this one."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium (Debian's package)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory):
    """moto's S3-compatible server as a real process on a loopback port."""
    try:
        proc, url = start_s3_server()
    except FileNotFoundError as e:
        pytest.fail(str(e))
    os.environ.update(S3_ENV)
    yield url
    proc.terminate()
    proc.wait()


@pytest.fixture(scope="module")
def pg_database():
    """A new PostgreSQL database with a unique name; dropped after."""
    name = f"curiosity_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    base = PG_ADMIN_URL.rsplit("/", 1)[0]
    yield f"{base}/{name}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="module")
def s3_bucket(s3_endpoint):
    import boto3

    name = f"curiosity-test-{uuid.uuid4().hex[:12]}"
    client = boto3.client("s3", endpoint_url=s3_endpoint, region_name="us-east-1")
    client.create_bucket(Bucket=name)
    yield name
    for page in client.get_paginator("list_objects_v2").paginate(
        Bucket=name
    ):  # pages of <= 1000, one call each
        if page.get("Contents"):
            client.delete_objects(
                Bucket=name, Delete={"Objects": [{"Key": o["Key"]} for o in page["Contents"]]}
            )
    client.delete_bucket(Bucket=name)


@pytest.fixture(scope="module", params=["sqlite-local", "postgres-s3"])
def backend_env(request) -> dict:
    """Settings (as CURIOSITY_ variables) for one backend; the embedded default needs none.
    PostgreSQL is migrated by `curiosity db upgrade`, as in production."""
    if request.param == "sqlite-local":
        return {}
    url = request.getfixturevalue("pg_database")
    bucket = request.getfixturevalue("s3_bucket")
    endpoint = request.getfixturevalue("s3_endpoint")
    env = {
        "CURIOSITY_DATABASE_URL": url,
        "CURIOSITY_BLOB_URL": f"s3://{bucket}/blobs",
        "CURIOSITY_S3_ENDPOINT_URL": endpoint,
        **S3_ENV,
    }
    subprocess.run(
        [sys.executable, "-m", "curiosity.cli", "db", "upgrade"],
        env={**os.environ, **env},
        check=True,
        capture_output=True,
    )
    return env


@pytest.fixture(scope="module")
def server(tmp_path_factory, backend_env):
    """A live `curiosity serve` on the backend, with small limits so that limit tests stay quick.
    Shared by a module's tests: each makes records with fresh ids and compares counts."""
    env = {
        "CURIOSITY_MAX_BODY_BYTES": str(4 << 20),
        "CURIOSITY_MAX_IMAGE_BYTES": str(2 << 20),
        "CURIOSITY_GRPC_MAX_MESSAGE_BYTES": str(4 << 20),
        **NO_WORKER,
        **backend_env,
    }
    srv = Server(tmp_path_factory.mktemp("serve"), env).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def blob_store(server):
    """The server's blob store, opened from the test process to look inside it."""
    from curiosity.service.storage.blobs import LocalBlobStore, S3BlobStore

    url = server.env.get("CURIOSITY_BLOB_URL")
    if url is None:
        return LocalBlobStore(server.data_dir / "blobs", fsync=False)
    bucket, _, prefix = url.removeprefix("s3://").partition("/")
    return S3BlobStore(bucket, prefix, endpoint_url=server.env["CURIOSITY_S3_ENDPOINT_URL"])


@pytest.fixture
def tmpfs(tmp_path):
    """mount(size) -> a fresh tmpfs of that many bytes under tmp_path; unmounted after. Root only
    (skipped otherwise): a small file system to fill, or to remount read-only."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    mounted = []

    def mount(size: int):
        path = tmp_path / f"mnt-{uuid.uuid4().hex[:6]}"
        path.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
        mounted.append(path)
        return path

    yield mount
    for path in mounted:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


# what starts a process (a server, a worker, a browser, a database) in a test module's source: those
# tests are `process` tests; `make test-quick` runs the others (the domain
# in-process) for the edit loop
PROCESS_MARKS = (
    "Server(",
    "subprocess",
    "LocalService",
    "start_s3_server",
    "browser",
    "pg_database",
    "backend_env",
    "multiprocessing",
    "Popen",
    "run_robot",
    "topology",
)


# the modules that take longest (minutes each, `make test`'s slowest-tests list), run first: xdist
# hands modules out in this order, so the long ones overlap the rest instead of
# running alone at the end
LONGEST_FIRST = (
    "tests/test_readme.py",
    "tests/service/jobs/test_jobs.py",
    "tests/cli/test_demo.py",
    "tests/service/jobs/test_ingest_during_jobs.py",
    "tests/workers/test_faults.py",
    "tests/test_topology.py",
    "tests/cli/test_loop.py",
    "tests/service/jobs/test_studies.py",
    "tests/cli/test_exchange.py",
    "tests/service/jobs/test_loop_job.py",
    "tests/service/jobs/test_ranks.py",
)


def pytest_collection_modifyitems(config, items):
    sources: dict[str, bool] = {}
    for item in items:
        path = str(item.path)
        if path not in sources:
            sources[path] = any(mark in item.path.read_text() for mark in PROCESS_MARKS)
        if sources[path] or {"server", "backend_env", "browser", "live"} & set(item.fixturenames):
            item.add_marker(pytest.mark.process)
    root = config.rootpath
    missing = [name for name in LONGEST_FIRST if not (root / name).exists()]
    if missing:
        raise pytest.UsageError(
            f"tests/conftest.py LONGEST_FIRST names modules that are not there: {missing}"
        )
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(
        key=lambda item: rank.get(item.path.relative_to(root).as_posix(), len(rank))
    )  # stable: the rest in order
