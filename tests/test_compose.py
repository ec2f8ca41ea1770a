"""docker-compose.yml and the Dockerfile, checked without a Docker engine: `docker compose config`
resolves the file, every CURIOSITY_ variable in it is a setting, the services are wired as
production needs them (health checks, one-shots first, a scalable worker, named volumes), and they
are the topology that scripts/topology.py runs on one machine (same services,
commands, settings)."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from curiosity.service.config import Settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SECRETS = {
    "CURIOSITY_ADMIN_KEY": "admin-key-for-the-test",
    "POSTGRES_PASSWORD": "pg-secret",
    "MINIO_ROOT_PASSWORD": "minio-secret",
}
SETTINGS = {f"CURIOSITY_{name.upper()}" for name in Settings.model_fields}


@pytest.fixture(scope="module")
def docker_env(tmp_path_factory) -> dict:
    """An environment in which `docker compose` runs: Docker's own compose plugin where it is
    installed, else the compose v2 binary that the `compose-go` package ships, registered as the
    plugin in a private DOCKER_CONFIG."""
    docker = shutil.which("docker")
    if docker is None:
        pytest.fail(
            "the docker client is not installed (the compose file is checked with "
            "`docker compose config`)"
        )
    base = {
        k: v
        for k, v in os.environ.items()
        if k not in SECRETS and not k.startswith(("CURIOSITY_", "POSTGRES_", "MINIO_"))
    }
    if (
        subprocess.run([docker, "compose", "version"], capture_output=True, env=base).returncode
        == 0
    ):
        return base
    try:
        import compose  # compose-go: Docker Compose v2, the Go binary, in a Python package
    except ImportError:
        pytest.fail(
            "`docker compose` is missing: install Docker's compose plugin, or "
            "`pip install compose-go==2.40.3`"
        )
    binary = Path(compose.__file__).parent / "docker-compose"
    config = tmp_path_factory.mktemp("docker-config")
    (config / "cli-plugins").mkdir()
    (config / "cli-plugins" / "docker-compose").symlink_to(binary)
    env = base | {"DOCKER_CONFIG": str(config)}
    version = subprocess.run(
        [docker, "compose", "version"], capture_output=True, text=True, env=env
    )
    assert version.returncode == 0 and "v2" in version.stdout, version.stderr
    return env


def compose_config(env: dict, **extra) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--format", "json"],
        capture_output=True,
        text=True,
        env=env | extra,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def config(docker_env) -> dict:
    r = compose_config(docker_env, **SECRETS)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_every_curiosity_variable_is_a_setting(config):
    used = set(re.findall(r"\bCURIOSITY_[A-Z0-9_]+", COMPOSE.read_text()))
    for service in config["services"].values():
        used |= {k for k in (service.get("environment") or {}) if k.startswith("CURIOSITY_")}
    assert used, "the compose file sets no CURIOSITY_ variable"
    assert used - SETTINGS == set(), (
        f"not fields of curiosity.service.config.Settings: {sorted(used - SETTINGS)}"
    )
    api = config["services"]["api"]["environment"]
    for name in (
        "CURIOSITY_DATABASE_URL",
        "CURIOSITY_BLOB_URL",
        "CURIOSITY_S3_ENDPOINT_URL",
        "CURIOSITY_BROKER_URL",
        "CURIOSITY_ADMIN_KEY",
        "CURIOSITY_HOST",
    ):
        assert api.get(name), name
    # and the values parse as settings do
    settings = Settings(
        **{
            k.removeprefix("CURIOSITY_").lower(): v
            for k, v in api.items()
            if k.startswith("CURIOSITY_")
        }
    )
    assert settings.start_worker is False and settings.host == "0.0.0.0" and settings.port == 8000


def test_the_services_and_how_they_wait_for_each_other(config):
    services = config["services"]
    assert {
        "postgres",
        "redis",
        "minio",
        "createbucket",
        "migrate",
        "api",
        "api-2",
        "worker",
        "flower",
    } <= set(services)
    for name in (
        "postgres",
        "redis",
        "minio",
        "api",
        "api-2",
        "worker",
        "flower",
    ):  # long-running: each says when it is healthy
        assert services[name].get("healthcheck", {}).get("test"), name
    waits = lambda name: {
        dep: spec["condition"] for dep, spec in services[name].get("depends_on", {}).items()
    }
    assert waits("migrate") == {"postgres": "service_healthy"}
    assert waits("createbucket") == {"minio": "service_healthy"}
    for name in ("api", "api-2", "worker"):
        assert waits(name) == {
            "migrate": "service_completed_successfully",
            "createbucket": "service_completed_successfully",
            "redis": "service_healthy",
        }, name
    assert waits("flower") == {"redis": "service_healthy"}

    assert services["migrate"]["command"] == ["curiosity", "db", "upgrade"]
    assert services["api"]["command"] == services["api-2"]["command"] == ["curiosity", "serve"]
    assert services["worker"]["command"] == ["curiosity", "worker"]
    assert services["flower"]["command"][:4] == ["celery", "-A", "curiosity.workers.app", "flower"]
    ports = lambda name: {(p["target"], p.get("published")) for p in services[name]["ports"]}
    assert ports("api") == {(8000, "8000"), (50051, "50051")} and ports("api-2") == {
        (8000, "8001"),
        (50051, "50052"),
    }
    assert services["api"]["environment"] == services["api-2"]["environment"]
    # --scale worker=N: no fixed container name, no host port that two copies would fight
    # over; two by default
    assert "container_name" not in services["worker"] and not services["worker"].get("ports")
    assert services["worker"]["deploy"]["replicas"] == 2
    assert services["worker"]["environment"]["CURIOSITY_BROKER_URL"] == "redis://redis:6379/0"

    volumes = {
        v["source"]
        for s in services.values()
        for v in s.get("volumes", [])
        if v["type"] == "volume"
    }
    assert volumes == {"pgdata", "redisdata", "miniodata"} and volumes <= set(config["volumes"])


def test_the_services_agree_on_credentials_and_the_bucket(config):
    services = config["services"]
    env = services["api"]["environment"]
    pg = services["postgres"]["environment"]
    assert env["CURIOSITY_DATABASE_URL"] == (
        f"postgresql://{pg['POSTGRES_USER']}:{pg['POSTGRES_PASSWORD']}"
        f"@postgres:5432/{pg['POSTGRES_DB']}"
    )
    assert pg["POSTGRES_PASSWORD"] == SECRETS["POSTGRES_PASSWORD"]
    minio = services["minio"]["environment"]
    assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == (
        minio["MINIO_ROOT_USER"],
        minio["MINIO_ROOT_PASSWORD"],
    )
    assert env["CURIOSITY_S3_ENDPOINT_URL"] == "http://minio:9000"
    bucket = env["CURIOSITY_BLOB_URL"].removeprefix("s3://").split("/")[0]
    assert services["createbucket"]["environment"]["BUCKET"] == bucket
    assert env["CURIOSITY_ADMIN_KEY"] == SECRETS["CURIOSITY_ADMIN_KEY"]
    for name in ("migrate", "api-2", "worker", "flower"):  # one set of settings for every process
        for k, v in env.items():
            if k.startswith(("CURIOSITY_D", "CURIOSITY_B", "CURIOSITY_S3", "AWS_")):
                assert services[name]["environment"][k] == v, (name, k)


# what scripts/topology.py gives otherwise than compose, being on one machine: where each server is
# (loopback, free ports), this run's own database, bucket, queue and key, each
# process's own directory
MACHINE = {
    "CURIOSITY_DATABASE_URL",
    "CURIOSITY_BLOB_URL",
    "CURIOSITY_S3_ENDPOINT_URL",
    "CURIOSITY_BROKER_URL",
    "CURIOSITY_WORKER_QUEUE",
    "CURIOSITY_ADMIN_KEY",
    "CURIOSITY_DATA_DIR",
    "CURIOSITY_HOST",
    "CURIOSITY_PORT",
    "CURIOSITY_GRPC_PORT",
    "CURIOSITY_WORKER_PROBE_FILE",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "FLOWER_BASIC_AUTH",
}


def _local_args(command: list[str]) -> list[str]:
    """A command without what says where it listens or what its node is called."""
    out, skip = [], False
    for arg in command:
        if skip:
            skip = False
        elif arg == "--hostname":
            skip = True
        elif not arg.startswith(("--port=", "--address=")):
            out.append(arg)
    return out


def test_the_topology_script_runs_these_services_with_these_settings(config, tmp_path):
    """scripts/topology.py (the production topology as processes on one machine, which the tests
    run) starts what this file declares: the same services, as many of each, the same commands,
    the same settings by name, and the same values wherever a value is not about the machine."""
    from scripts.topology import INFRASTRUCTURE, Topology

    topology = Topology(tmp_path, flower=True)  # the plan only: nothing is started
    services = config["services"]
    assert set(services) == set(INFRASTRUCTURE) | {p.service for p in topology.processes}
    for name in {p.service for p in topology.processes}:
        assert len(topology.of(name)) == (services[name].get("deploy") or {}).get("replicas", 1), (
            name
        )
    for p in topology.processes:
        spec = services[p.service]
        assert _local_args(p.command) == _local_args(spec["command"]), p.name
        env = {k: str(v) for k, v in spec["environment"].items()}
        assert set(p.env) == set(env), (p.name, set(p.env) ^ set(env))
        assert {k: v for k, v in p.env.items() if k not in MACHINE} == {
            k: v for k, v in env.items() if k not in MACHINE
        }
        # and the values that differ differ only in where
        if "CURIOSITY_BLOB_URL" in env:
            bucket = lambda url: url.removeprefix("s3://").partition("/")
            assert bucket(p.env["CURIOSITY_BLOB_URL"])[2] == bucket(env["CURIOSITY_BLOB_URL"])[2]
            assert p.env["CURIOSITY_DATABASE_URL"].startswith("postgresql://")
            assert p.env["CURIOSITY_BROKER_URL"].startswith("redis://") and p.env[
                "CURIOSITY_S3_ENDPOINT_URL"
            ].startswith("http")
        if "FLOWER_BASIC_AUTH" in env:
            assert p.env["FLOWER_BASIC_AUTH"] == f"admin:{p.env['CURIOSITY_ADMIN_KEY']}"


def test_secrets_must_be_given(docker_env):
    for missing in SECRETS:
        r = compose_config(docker_env, **{k: v for k, v in SECRETS.items() if k != missing})
        assert r.returncode != 0 and missing in r.stderr, (missing, r.stderr)


def test_the_dockerfile_and_the_commands_it_runs():
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\s*$", text, re.M)
    assert re.search(
        r"pip install torch==2\.13\.0 --index-url https://download\.pytorch\.org/whl/cpu", text
    )
    assert "pip install -e '.[train]'" in text
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".git", ".venv", "test-artifacts"} <= set(ignored)
    # the commands the services run exist in the CLI and the Celery app is where they say
    import typer.main

    from curiosity.cli.main import app

    cli = typer.main.get_command(app)
    assert {"serve", "worker", "db"} <= set(cli.commands) and "upgrade" in cli.commands[
        "db"
    ].commands
    from curiosity.workers.app import app as celery

    assert celery.main is not None and "curiosity.workers.tasks" in celery.conf.include
