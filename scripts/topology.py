"""The production topology on this machine, on loopback: the services of docker-compose.yml as
processes, the demo's loop against them as a client, then everything stopped and removed.

    python scripts/topology.py           # or: make topology (prints each step's wall time)
    python scripts/topology.py --keep    # leave it up after the loop; Ctrl-C stops it and cleans up

| docker-compose.yml | here |
|---|---|
| postgres | a new database on the machine's PostgreSQL server (`--postgres`), dropped at the end |
| redis | the machine's Redis (`--redis`), this run's own queue (CURIOSITY_WORKER_QUEUE); |
| | the run's traces deleted at the end |
| minio | `moto_server` (the moto[server] package): an S3 server on a free port |
| createbucket | a new bucket, emptied and removed at the end |
| migrate | `curiosity db upgrade`, once, before any API process or worker starts |
| api, api-2 | `curiosity serve` twice, each on its own REST and gRPC ports, no worker beside it |
| worker | `curiosity worker` twice (compose: `deploy.replicas: 2`) |
| flower | `celery -A curiosity.workers.app flower` |

Every process gets the settings that docker-compose.yml gives its service, under the same names
(tests/test_compose.py holds the two equal); only the values differ: loopback addresses, free
ports, this run's database, bucket and queue.

The loop (`run_loop`): two simulated robots, one over REST to `api` and one over a gRPC stream to
`api-2`; a training job (the tiny preset: the path, not the figures, which are the demo's to
show); promote; the index job; /retrieve and /graspmap from both API processes, which must answer
alike; more records, which both galleries take in (each embedded once, by one of them); then a
third API process, started after all that, which must answer alike too, from the persisted
gallery, having embedded nothing. The training job is data-parallel over both workers
(`workers: 2`: rank 0 on one, rank 1 on the other, gloo on loopback).

What a run leaves in Redis (`redis_leftovers`): keys named after the run (its queue, the queue's
binding tables, its workers' pidbox queues), members of kombu's global binding tables that name
the run, and entries of kombu's global `unacked` hash (and `unacked_index`) whose routing key is
the run's queue: a consumer killed between delivery and ack leaves its message there, under no key
of the queue's name. Workers stop cold (SIGQUIT, then SIGKILL of their session): a warm shutdown
would wait for a training job to end.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from curiosity.service.jobs.lifecycle import TERMINAL

PG_ADMIN_URL = os.environ.get(
    "CURIOSITY_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"
)
REDIS_URL = os.environ.get("CURIOSITY_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")

# the services of docker-compose.yml that are not a Curiosity process, and what stands for each here
INFRASTRUCTURE = {
    "postgres": "a new database on the machine's PostgreSQL server",
    "redis": "the machine's Redis, with this run's own queue",
    "minio": "moto_server, an S3 server on a free loopback port",
    "createbucket": "a new bucket on it",
}
# what a small run sends: each robot's counts (some of every kind, and views of a few held-out
# objects to query with) and the training job (not evaluated: the demo and its test show that)
ROBOT = {"grasps": 12, "pushes": 6, "pokes": 6, "views": 6}
EVAL_OBJECTS = 4
LATE = {"grasps": 3, "views": 2}  # sent after the index was built: what the galleries add
TRAIN = {
    "preset": "tiny",
    "evaluate": False,
    "name": "topology",
    "workers": 2,
}  # two ranks: one on each worker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def executable(name: str) -> str:
    """A command of this environment (the virtual environment's bin beside this Python first)."""
    beside = Path(sys.executable).parent / name
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise RuntimeError(f"{name} is not installed (make install)")
    return found


class TopologyError(RuntimeError):
    pass


@dataclass
class Process:
    """One process of the topology: the docker-compose.yml service it stands for, its command as
    compose writes it (`curiosity ...`), and the environment compose gives that service."""

    name: str  # its own: api, api-2, worker-1, ...
    service: str  # the docker-compose.yml service
    command: list[str]
    env: dict[str, str]
    oneshot: bool = False
    log_path: Path | None = None
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:  # an API process's REST base URL
        return f"http://127.0.0.1:{self.env['CURIOSITY_PORT']}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.env['CURIOSITY_GRPC_PORT']}"

    def start(self, root: Path) -> None:
        self.log_path = root / "logs" / f"{self.name}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        Path(self.env.get("CURIOSITY_DATA_DIR", root)).mkdir(parents=True, exist_ok=True)
        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith(("CURIOSITY_", "AWS_", "FLOWER_"))
        }
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [executable(self.command[0]), *self.command[1:]],
                env=env | self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=root,
                start_new_session=True,
            )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, chars: int = 3000) -> str:
        return (
            self.log_path.read_text(errors="replace")[-chars:]
            if self.log_path and self.log_path.exists()
            else ""
        )

    def stop(self, grace: float = 20) -> None:
        """SIGTERM (a worker: SIGQUIT, Celery's cold shutdown, which does not wait for a running
        job), then SIGKILL of its session (the process and any child it left: loader processes)."""
        if self.proc is None:
            return
        if self.alive():
            self.proc.send_signal(signal.SIGQUIT if self.service == "worker" else signal.SIGTERM)
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):  # the session is gone already
            pass
        self.proc.wait()


@dataclass
class Topology:
    """The production topology on loopback: `start()`, then clients talk to `apis`; `stop()` ends
    every process and removes the database, the bucket and the queue's keys. Nothing is started
    before `start()`: `processes` is the plan (tests/test_compose.py reads it)."""

    root: Path
    # a URL on the server; this run's database is created beside its database
    postgres: str = PG_ADMIN_URL
    redis: str = REDIS_URL
    apis: int = 2
    workers: int = 2
    flower: bool | None = None  # None: when the flower package is installed
    settings: dict = field(
        default_factory=dict
    )  # more CURIOSITY_ settings for every Curiosity process
    admin_key: str = field(default_factory=lambda: "topology-" + secrets.token_urlsafe(16))
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex[:10])

    def __post_init__(self) -> None:
        self.root = Path(self.root).resolve()
        if self.flower is None:
            self.flower = importlib.util.find_spec("flower") is not None
        self.database = f"curiosity_topology_{self.run_id}"
        self.bucket = f"curiosity-topology-{self.run_id}"
        self.queue = f"curiosity-topology-{self.run_id}"
        self.s3_port = free_port()
        self.s3: subprocess.Popen | None = None
        self.created: set[str] = set()  # what start() made and stop() must remove
        self.processes = self.plan()
        self.cleaned: dict[str, bool] = {}
        self.redis_removed: dict[str, int] = {}

    # --- the plan -------------------------------------------------------------------------------

    @property
    def database_url(self) -> str:
        return f"{self.postgres.rsplit('/', 1)[0]}/{self.database}"

    @property
    def s3_url(self) -> str:
        return f"http://127.0.0.1:{self.s3_port}"

    def common_env(self, name: str) -> dict[str, str]:
        """What docker-compose.yml's x-curiosity-env gives every Curiosity process."""
        return {
            "CURIOSITY_DATABASE_URL": self.database_url,
            "CURIOSITY_BLOB_URL": f"s3://{self.bucket}/blobs",
            "CURIOSITY_S3_ENDPOINT_URL": self.s3_url,
            "CURIOSITY_S3_REGION": "us-east-1",
            "CURIOSITY_BROKER_URL": self.redis,
            "CURIOSITY_WORKER_QUEUE": self.queue,
            "CURIOSITY_ADMIN_KEY": self.admin_key,
            "CURIOSITY_AUTO_MIGRATE": "false",
            "CURIOSITY_DATA_DIR": str(self.root / name / "data"),
            "AWS_ACCESS_KEY_ID": "topology",  # moto accepts any
            "AWS_SECRET_ACCESS_KEY": "topology",
            "AWS_DEFAULT_REGION": "us-east-1",
        }

    def curiosity_env(self, name: str, **more: str) -> dict[str, str]:
        return self.common_env(name) | more | {k: str(v) for k, v in self.settings.items()}

    def api_process(self, n: int) -> Process:
        name = "api" if n == 1 else f"api-{n}"
        return Process(
            name,
            "api" if n == 1 else "api-2",
            ["curiosity", "serve"],
            self.curiosity_env(
                name,
                CURIOSITY_HOST="127.0.0.1",
                CURIOSITY_PORT=str(free_port()),
                CURIOSITY_GRPC_PORT=str(free_port()),
                CURIOSITY_START_WORKER="false",
            ),
        )

    def plan(self) -> list[Process]:
        out = [
            Process(
                "migrate",
                "migrate",
                ["curiosity", "db", "upgrade"],
                self.curiosity_env("migrate"),
                oneshot=True,
            )
        ]
        for n in range(1, self.workers + 1):
            name = f"worker-{n}"
            out.append(
                Process(
                    name,
                    "worker",
                    ["curiosity", "worker", "--hostname", f"{name}-{self.run_id}@%h"],
                    self.curiosity_env(
                        name, CURIOSITY_WORKER_PROBE_FILE=str(self.root / name / "alive")
                    ),
                )
            )
        out += [self.api_process(n) for n in range(1, self.apis + 1)]
        if self.flower:
            self.flower_port = free_port()
            out.append(
                Process(
                    "flower",
                    "flower",
                    [
                        "celery",
                        "-A",
                        "curiosity.workers.app",
                        "flower",
                        f"--port={self.flower_port}",
                        "--address=127.0.0.1",
                    ],
                    self.common_env("flower") | {"FLOWER_BASIC_AUTH": f"admin:{self.admin_key}"},
                )
            )
        return out

    def of(self, service: str) -> list[Process]:
        return [p for p in self.processes if p.service == service]

    @property
    def api_processes(self) -> list[Process]:
        return [p for p in self.processes if p.service in ("api", "api-2")]

    # --- start and stop -------------------------------------------------------------------------

    def __enter__(self) -> Topology:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self, timeout: float = 240) -> Topology:
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            self._create_database()
            self._start_s3()
            self._create_bucket()
            self._check_redis()
            migrate = self.processes[0]
            migrate.start(self.root)
            if migrate.proc.wait(timeout) != 0:
                raise TopologyError(f"curiosity db upgrade failed: {migrate.log_tail()}")
            for p in self.processes[1:]:
                p.start(self.root)
            deadline = time.monotonic() + timeout
            for p in self.processes[1:]:
                self.wait_ready(p, deadline)
        except BaseException:
            self.stop()
            raise
        return self

    def add_api(self, timeout: float = 180) -> Process:
        """Another API process, like the others (a new one, started late)."""
        p = self.api_process(len(self.api_processes) + 1)
        self.processes.append(p)
        p.start(self.root)
        self.wait_ready(p, time.monotonic() + timeout)
        return p

    def wait_ready(self, p: Process, deadline: float) -> None:
        """Until the process answers as its compose health check asks (TopologyError if it exits or
        the deadline passes)."""
        while True:
            if not p.alive():
                raise TopologyError(f"{p.name} exited ({p.proc.returncode}): {p.log_tail()}")
            if self._ready(p):
                return
            if time.monotonic() > deadline:
                raise TopologyError(f"{p.name} was not ready in time: {p.log_tail()}")
            time.sleep(0.2)

    def _ready(self, p: Process) -> bool:
        if p.service in ("api", "api-2"):
            try:
                return httpx.get(p.url + "/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False
        # the probe file, touched from a thread (as compose's check reads it)
        if p.service == "worker":
            probe = Path(p.env["CURIOSITY_WORKER_PROBE_FILE"])
            return probe.exists() and time.time() - probe.stat().st_mtime < 60
        if p.service == "flower":
            try:
                socket.create_connection(("127.0.0.1", self.flower_port), 1).close()
                return True
            except OSError:
                return False
        return True

    def _create_database(self) -> None:
        import psycopg

        with psycopg.connect(self.postgres, autocommit=True, connect_timeout=10) as conn:
            conn.execute(f'CREATE DATABASE "{self.database}"')
        self.created.add("database")

    def _start_s3(self) -> None:
        self.s3 = subprocess.Popen(
            [executable("moto_server"), "-H", "127.0.0.1", "-p", str(self.s3_port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        for _ in range(300):
            try:
                httpx.get(self.s3_url, timeout=1)
                return
            except httpx.HTTPError:
                if self.s3.poll() is not None:
                    raise TopologyError(f"moto_server exited ({self.s3.returncode})") from None
                time.sleep(0.1)
        raise TopologyError("moto_server did not answer")

    def _s3_client(self):
        import boto3

        return boto3.client(
            "s3",
            endpoint_url=self.s3_url,
            region_name="us-east-1",
            aws_access_key_id="topology",
            aws_secret_access_key="topology",
        )

    def _create_bucket(self) -> None:
        self._s3_client().create_bucket(Bucket=self.bucket)
        self.created.add("bucket")

    def _redis(self):
        import redis

        return redis.Redis.from_url(self.redis, socket_timeout=5)

    def _check_redis(self) -> None:
        self._redis().ping()
        self.created.add("queue")

    def stop(self) -> None:
        """Every process ended (API processes and Flower first, then workers), then the bucket, the
        database and what of the run is in Redis removed; what was removed is in `cleaned`."""
        for p in sorted(self.processes, key=lambda p: p.service == "worker"):
            p.stop(grace=10 if p.service == "worker" else 20)
        if "bucket" in self.created:
            self.cleaned["bucket"] = self._remove_bucket()
        if self.s3 is not None and self.s3.poll() is None:
            self.s3.terminate()
            try:
                self.s3.wait(10)
            except subprocess.TimeoutExpired:
                self.s3.kill()
                self.s3.wait()
        if "database" in self.created:
            self.cleaned["database"] = self._drop_database()
        if "queue" in self.created:
            self.cleaned["queue"] = self._remove_queue()
        self.created.clear()

    def _remove_bucket(self) -> bool:
        try:
            client = self._s3_client()
            for page in client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket):
                for obj in page.get("Contents", []):
                    client.delete_object(Bucket=self.bucket, Key=obj["Key"])
            client.delete_bucket(Bucket=self.bucket)
            return True
        except Exception as e:  # noqa: BLE001 - reported; the S3 server goes next anyway
            print(f"topology: the bucket {self.bucket} was not removed: {e}", file=sys.stderr)
            return False

    def _drop_database(self) -> bool:
        import psycopg

        try:
            with psycopg.connect(self.postgres, autocommit=True, connect_timeout=10) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{self.database}" WITH (FORCE)')
            return True
        except Exception as e:  # noqa: BLE001
            print(f"topology: the database {self.database} was not dropped: {e}", file=sys.stderr)
            return False

    def redis_leftovers(self) -> dict[str, list]:
        """What of this run is in Redis: "keys" named after it (the queue and its priority lists,
        its binding tables, the workers' pidbox queues: their node names carry the run id),
        "bindings" (members of kombu's global binding tables naming the run, e.g. the workers'
        pidbox queues in _kombu.binding.celery.pidbox) and "unacked" (delivery tags in kombu's
        global `unacked` hash or `unacked_index` whose message was routed to the run's queue)."""
        import json

        r = self._redis()
        keys = [k.decode() for k in r.scan_iter(match=f"*{self.run_id}*", count=1000)]
        bindings = []
        for table in r.scan_iter(match="_kombu.binding*", count=1000):
            if table.decode() in keys or r.type(table) not in (b"set", b"zset"):
                continue
            members = r.smembers(table) if r.type(table) == b"set" else r.zrange(table, 0, -1)
            bindings += [(table.decode(), m.decode()) for m in members if self.run_id.encode() in m]
        unacked = []
        for tag, value in r.hscan_iter("unacked", count=1000):
            try:  # kombu: [message, exchange, routing key]
                _message, exchange, routing_key = json.loads(value)
            except (ValueError, TypeError):
                continue
            if self.queue in (routing_key, exchange):
                unacked.append(tag.decode())
        ours = set(unacked)
        # an index entry outlives its hash entry when a consumer died between the two writes
        indexed = {t.decode() for t, _ in r.zscan_iter("unacked_index", count=1000)}
        unacked += sorted(t for t in indexed - ours if self.run_id in t)
        return {"keys": keys, "bindings": bindings, "unacked": unacked}

    def _remove_queue(self) -> bool:
        """Everything `redis_leftovers` finds, deleted; nothing of another run or user touched."""
        try:
            r = self._redis()
            found = self.redis_leftovers()
            self.redis_removed = {
                k: len(v) for k, v in found.items()
            }  # what there was, for the record
            if found["keys"]:
                r.delete(*found["keys"])
            for table, member in found["bindings"]:
                r.srem(table, member) if r.type(table) == b"set" else r.zrem(table, member)
            for tag in found["unacked"]:
                r.hdel("unacked", tag)
                r.zrem("unacked_index", tag)
            return True
        except Exception as e:  # noqa: BLE001
            print(f"topology: what the run left in Redis was not removed: {e}", file=sys.stderr)
            return False

    def leftovers(self) -> dict[str, bool]:
        """After stop(): whether anything of this run is still there (the test asserts none is)."""
        import psycopg

        with psycopg.connect(self.postgres, autocommit=True, connect_timeout=10) as conn:
            database = conn.execute(
                "SELECT 1 FROM pg_database WHERE datname = %s", (self.database,)
            ).fetchone()
        return {
            "database": database is not None,
            "redis": any(self.redis_leftovers().values()),
            "processes": any(p.alive() for p in self.processes)
            or (self.s3 is not None and self.s3.poll() is None),
        }


# --- the loop, as a client ------------------------------------------------------------------------


class LoopFailed(AssertionError):
    pass


def check(condition, message: str) -> None:
    if not condition:
        raise LoopFailed(message)


@dataclass
class Loop:
    topology: Topology
    say: callable = print
    timings: list[tuple[str, float]] = field(default_factory=list)
    figures: dict = field(default_factory=dict)

    def client(self, p: Process) -> httpx.Client:
        return httpx.Client(
            base_url=p.url,
            headers={"Authorization": f"Bearer {self.topology.admin_key}"},
            timeout=120,
        )

    def step(self, name: str):
        loop = self

        class _Step:
            def __enter__(self):
                self.start = time.perf_counter()
                loop.say(f"-- {name}")

            def __exit__(self, exc_type, *_):
                elapsed = time.perf_counter() - self.start
                loop.timings.append((name + ("" if exc_type is None else " (failed)"), elapsed))
                loop.say(f"   {elapsed:.1f} s")

        return _Step()


def robot(
    topology: Topology, name: str, api: Process, *, seed: int, grpc: bool = False, **counts: int
) -> subprocess.Popen:
    """`curiosity robot` (the simulated robot and the SDK, a client of the wire only) sending to one
    API process, over REST or a gRPC stream; its output in logs/<name>.log."""
    args = [
        executable("curiosity"),
        "robot",
        "--server",
        api.url,
        "--robot-id",
        name,
        "--seed",
        str(seed),
        "--spool",
        str(topology.root / name / "spool"),
        "--image-size",
        "128",
    ]
    args += ["--grpc", api.grpc_target] if grpc else []
    for option, n in counts.items():
        args += [f"--{option.replace('_', '-')}", str(n)]
    log = topology.root / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CURIOSITY_")} | {
        "CURIOSITY_KEY": topology.admin_key
    }
    with open(log, "ab") as out:
        return subprocess.Popen(
            args, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=topology.root
        )


def _robots(loop: Loop, *robots: tuple[str, subprocess.Popen]) -> None:
    for name, proc in robots:
        code = proc.wait(600)
        log = (loop.topology.root / "logs" / f"{name}.log").read_text(errors="replace")
        check(code == 0, f"the robot {name} did not deliver everything ({code}): {log[-2000:]}")


def call(c: httpx.Client, method: str, path: str, tries: int = 4, **kwargs) -> httpx.Response:
    """A request that only reads (GET, /retrieve, /graspmap), sent again when the connection failed
    under it: a keep-alive connection the server closed as idle just as the client reused it (on a
    busy machine the client can sleep past uvicorn's 5 s keep-alive)."""
    for attempt in range(tries):
        try:
            return c.request(method, path, **kwargs)
        except (httpx.RemoteProtocolError, httpx.ReadError, httpx.ConnectError, httpx.WriteError):
            if attempt == tries - 1:
                raise
            time.sleep(0.5)


def _wait_job(c: httpx.Client, job_id: str, timeout: float = 900) -> dict:
    from curiosity.cli.polling import wait_until

    job = wait_until(
        lambda: call(c, "GET", f"/jobs/{job_id}").json(),
        lambda j: j["status"] in TERMINAL,
        timeout=timeout,
        interval=0.5,
    )
    check(
        job["status"] == "succeeded",
        f"job {job_id} ({job.get('kind')}) {job['status']}: {job.get('error')}",
    )
    return job


def _rank_workers(loop: Loop, c: httpx.Client, job: dict) -> dict[int, str]:
    """Which topology process ran each rank of a data-parallel job (from its events: rank 0's
    status event and "rank r joined" name the worker, host:pid:tag); LoopFailed unless each rank
    ran on a worker of its own, once."""
    import json

    events = [
        json.loads(line[len("data: ") :])
        for line in call(c, "GET", f"/jobs/{job['id']}/events").text.splitlines()
        if line.startswith("data: ")
    ]
    held = [(0, e["worker"]) for e in events if e.get("status") == "running" and "worker" in e]
    held += [
        (int(e["message"].split()[1]), e["worker"])
        for e in events
        if str(e.get("message", "")).startswith("rank ") and e["message"].endswith(" joined")
    ]
    by_pid = {p.proc.pid: p.name for p in loop.topology.of("worker")}
    ranks = {rank: by_pid.get(int(worker.split(":")[1]), worker) for rank, worker in held}
    want = TRAIN["workers"]
    check(
        job["config"]["workers"] == want
        and len(held) == want
        and sorted(ranks) == list(range(want))
        and set(ranks.values()) == set(by_pid.values()),
        f"the ranks did not run one on each worker: {held}",
    )
    return ranks


def _image_count(c: httpx.Client) -> int:
    n, cursor = 0, None
    while True:
        page = call(
            c,
            "GET",
            "/interactions",
            params={"limit": 500, **({"cursor": cursor} if cursor else {})},
        ).json()
        n += sum(len(r["images"]) for r in page["items"])
        cursor = page.get("next_cursor")
        if not cursor:
            return n


def _wait_serving(
    loop: Loop, apis: list[Process], model_id: str, images: int, timeout: float = 120
) -> None:
    """Until every API process serves the model with a gallery of `images` images."""
    want = (f"serving model {model_id}", f"ready: {images} images")
    deadline = time.monotonic() + timeout
    for p in apis:
        with loop.client(p) as c:
            while True:
                checks = call(c, "GET", "/readyz").json()["checks"]
                if (checks["model"], checks["retrieval"]) == want:
                    break
                check(time.monotonic() < deadline, f"{p.name} does not serve {want}: {checks}")
                time.sleep(0.3)


def _answers(loop: Loop, apis: list[Process], image: bytes, k: int = 10) -> list[dict]:
    """/retrieve from each API process; LoopFailed unless they answer alike."""
    files = [("image", ("query.png", image, "image/png"))]
    answers = []
    for p in apis:
        with loop.client(p) as c:
            r = call(c, "POST", "/retrieve", params={"k": k}, files=files)
            check(r.status_code == 200, f"/retrieve on {p.name}: {r.status_code} {r.text[:300]}")
            answers.append(r.json())
    first = answers[0]
    for p, other in zip(apis[1:], answers[1:]):
        same = (
            other["model_id"] == first["model_id"]
            and [n["interaction_id"] for n in other["neighbors"]]
            == [n["interaction_id"] for n in first["neighbors"]]
            and [n["sha256"] for n in other["neighbors"]]
            == [n["sha256"] for n in first["neighbors"]]
            and all(
                abs(x["score"] - y["score"]) <= 1e-5
                for x, y in zip(first["neighbors"], other["neighbors"])
            )
        )
        check(same, f"{p.name} answers /retrieve otherwise than {apis[0].name}: {other} != {first}")
    return first["neighbors"]


def _gallery_counts(loop: Loop, p: Process) -> dict[str, float]:
    """curiosity_gallery_added_images_total by source, from the process's /metrics."""
    with loop.client(p) as c:
        text = call(c, "GET", "/metrics").text
    found = re.findall(
        r'^curiosity_gallery_added_images_total\{source="(\w+)"\} (\S+)$', text, re.M
    )
    return {"embedded": 0.0, "persisted": 0.0} | {source: float(v) for source, v in found}


def run_loop(topology: Topology, say=print) -> Loop:
    """The demo's loop against a started topology, as a client; LoopFailed at the first thing that
    is not as it must be. The Loop holds each step's wall time and the figures."""
    loop = Loop(topology, say)
    a, b = topology.api_processes[:2]
    with loop.step("robots: one over REST to api, one over a gRPC stream to api-2, at once"):
        _robots(
            loop,
            (
                "arm-rest",
                robot(topology, "arm-rest", a, seed=0, eval_objects=EVAL_OBJECTS, **ROBOT),
            ),
            ("arm-grpc", robot(topology, "arm-grpc", b, seed=1, grpc=True, **ROBOT)),
        )
        with loop.client(a) as ca, loop.client(b) as cb:
            stats = call(ca, "GET", "/stats").json()["counts"]
            check(
                call(cb, "GET", "/stats").json()["counts"] == stats,
                "the API processes count the records otherwise",
            )
            images = _image_count(ca)
        loop.figures["records"], loop.figures["images"] = stats, images
    with loop.client(a) as ca, loop.client(b) as cb:
        with loop.step("train (cpu preset, a few steps), 2 ranks: one on each worker"):
            r = ca.post("/jobs/train", json=TRAIN)
            check(r.status_code == 202, f"POST /jobs/train: {r.status_code} {r.text}")
            job = _wait_job(
                cb, r.json()["job_id"]
            )  # the job row is the same seen from either process
            model_id = job["model_id"]
            loop.figures["model"] = model_id
            loop.figures["ranks"] = _rank_workers(loop, cb, job)
        with loop.step("promote on api-2, index, both API processes serve it"):
            r = cb.post(f"/models/{model_id}/promote")
            check(r.status_code == 200, f"promote: {r.status_code} {r.text}")
            if r.json()["index_job_id"]:
                _wait_job(ca, r.json()["index_job_id"])
            _wait_serving(loop, [a, b], model_id, images)
        with loop.step("/retrieve and /graspmap from both API processes"):
            views = call(ca, "GET", "/interactions", params={"kind": "views", "limit": 500}).json()[
                "items"
            ]
            held_out = [v for v in views if v["meta"].get("split") == "eval"]
            check(held_out, "no held-out views were stored")
            query = call(ca, "GET", f"/blobs/{held_out[0]['images'][0]['sha256']}").content
            neighbors = _answers(loop, [a, b], query)
            check(len(neighbors) == 10, f"/retrieve answered {len(neighbors)} neighbours")
            grasp = call(ca, "GET", "/interactions", params={"kind": "grasp", "limit": 1}).json()[
                "items"
            ][0]
            image = call(ca, "GET", f"/blobs/{grasp['images'][0]['sha256']}").content
            maps = []
            for c in (ca, cb):
                r = call(
                    c, "POST", "/graspmap", files=[("image", ("grasp.png", image, "image/png"))]
                )
                check(r.status_code == 200, f"/graspmap: {r.status_code} {r.text[:300]}")
                maps.append(r.json())
            check(
                maps[0]["shape"] == maps[1]["shape"]
                and maps[0]["best"] == maps[1]["best"]
                and all(
                    abs(x - y) <= 1e-5
                    for x, y in zip(maps[0]["probabilities"], maps[1]["probabilities"])
                ),
                "the API processes answer /graspmap otherwise",
            )
            loop.figures["graspmap"] = {"shape": maps[0]["shape"], "best": maps[0]["best"]}
        with loop.step("records after the index: both galleries take them in"):
            _robots(loop, ("arm-late", robot(topology, "arm-late", b, seed=2, **LATE)))
            total = _image_count(ca)
            _wait_serving(loop, [a, b], model_id, total)
            added = total - images
            new = call(
                ca,
                "GET",
                "/interactions",
                params={"robot_id": "arm-late", "kind": "grasp", "limit": 1},
            ).json()
            new = new["items"][0]
            new_image = call(ca, "GET", f"/blobs/{new['images'][0]['sha256']}").content
            top = _answers(loop, [a, b], new_image)[0]
            check(
                top["interaction_id"] == new["id"],
                f"a new record is not its own image's nearest: {top}",
            )
            counts = {p.name: _gallery_counts(loop, p) for p in (a, b)}
            embedded = sum(c["embedded"] for c in counts.values())
            check(
                embedded == added,
                f"{added} images arrived after the index; the API processes embedded {counts}",
            )
            loop.figures["added after the index"] = {"images": added, "by process": counts}
    with loop.step("a third API process, started now, answers alike from the persisted gallery"):
        c3 = topology.add_api()
        _wait_serving(loop, [c3], model_id, total)
        _answers(loop, [a, b, c3], query)
        _answers(loop, [a, b, c3], new_image)
        counts = _gallery_counts(loop, c3)
        check(
            counts == {"embedded": 0.0, "persisted": float(added)},
            f"the third API process embedded what was persisted: {counts}",
        )
        loop.figures["third API process"] = counts
        c3.stop()
    return loop


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--postgres",
        default=PG_ADMIN_URL,
        help="a URL on the PostgreSQL server (its database is "
        "only connected to, to create and drop this run's)",
    )
    parser.add_argument(
        "--redis", default=REDIS_URL, help="the Redis broker URL (this run uses its own queue)"
    )
    parser.add_argument(
        "--dir",
        type=Path,
        help="where the processes' data and logs go (default: a temporary "
        "directory, removed after a run that passed)",
    )
    parser.add_argument(
        "--keep", action="store_true", help="leave the topology up after the loop, until Ctrl-C"
    )
    args = parser.parse_args(argv)
    root = args.dir or Path(tempfile.mkdtemp(prefix="curiosity-topology-"))
    started = time.perf_counter()
    topology = Topology(root, postgres=args.postgres, redis=args.redis)
    ok = False
    try:
        t = time.perf_counter()
        print(
            f"-- start: {', '.join(p.name for p in topology.processes)}; "
            f"{', '.join(f'{k} ({v})' for k, v in INFRASTRUCTURE.items())}",
            flush=True,
        )
        topology.start()
        start_s = time.perf_counter() - t
        print(f"   {start_s:.1f} s", flush=True)
        loop = run_loop(topology, say=lambda line: print(line, flush=True))
        loop.timings.insert(0, ("start the topology", start_s))
        for name, value in loop.figures.items():
            print(f"{name}: {value}")
        print("wall time of each step:")
        for name, seconds in loop.timings:
            print(f"  {seconds:7.1f} s  {name}")
        ok = True
        if args.keep:
            print(
                "\nup: "
                f"{', '.join(f'{p.name} {p.url}' for p in topology.api_processes if p.alive())}; "
                f"admin key {topology.admin_key}; Ctrl-C stops it",
                flush=True,
            )
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
    except (TopologyError, LoopFailed) as e:
        print(f"topology failed: {e}\nlogs in {root / 'logs'}", file=sys.stderr)
    except Exception:  # noqa: BLE001 - said, and everything is still stopped and removed
        traceback.print_exc()
        print(f"topology failed; logs in {root / 'logs'}", file=sys.stderr)
    finally:
        topology.stop()
        print(
            f"stopped; removed: {topology.cleaned} (from Redis: {topology.redis_removed}); "
            f"total {time.perf_counter() - started:.0f} s",
            flush=True,
        )
    if ok and args.dir is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
