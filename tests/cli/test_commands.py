"""The `curiosity` command line as a person uses it, through typer's runner against a live server:
train and watch, jobs, models, keys made by the server, one-line errors with exit statuses."""

import json
import os
import re
import signal
import socket
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from curiosity.cli.main import EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE, app
from curiosity.service.version import __version__
from tests.service.jobs.test_jobs import FAST_LEASE, TINY, seed_records
from tests.support import ADMIN_KEY, Server, free_port

runner = CliRunner()


@pytest.fixture(autouse=True)
def _own_environment(monkeypatch):
    """Commands put their --data-dir and ports into the environment (for child processes): keep
    that from reaching the next test."""
    from curiosity.service.config import get_settings

    for name in [n for n in os.environ if n.startswith("CURIOSITY_")]:
        monkeypatch.delenv(name)
    yield
    for name in [n for n in os.environ if n.startswith("CURIOSITY_")]:
        del os.environ[
            name
        ]  # what the commands set; monkeypatch then puts back what was there before
    get_settings.cache_clear()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("cli"), dict(FAST_LEASE)).start()
    with srv.client() as c:
        seed_records(c)
    yield srv
    srv.stop()


def run(*args: str, env: dict | None = None):
    return runner.invoke(app, list(args), env=env)


def as_client(srv: Server, key: str = ADMIN_KEY) -> dict:
    return {"CURIOSITY_SERVER": srv.url, "CURIOSITY_KEY": key}


def one_line_error(result) -> str:
    lines = result.output.strip().splitlines()
    assert (
        len(lines) == 1 and lines[0].startswith("curiosity: ") and "Traceback" not in result.output
    ), result.output
    return lines[0]


def test_version():
    result = run("--version")
    assert result.exit_code == 0 and result.output.strip() == f"curiosity {__version__}"


def test_train_watches_the_job_then_models_list_show_and_promote(live):
    env = as_client(live)
    result = run(
        "train",
        "--preset",
        "tiny",
        "--stage1-iters",
        str(TINY["stage1_iters"]),
        "--stage2-cycles",
        str(TINY["stage2_cycles"]),
        "--batch-size",
        str(TINY["batch_size"]),
        "--grasp-distill-steps",
        "2",
        "--no-evaluate",
        "--name",
        "from-the-cli",
        env=env,
    )
    assert result.exit_code == 0, result.output
    model_id = result.output.strip().splitlines()[-1]
    # not a terminal: progress comes as lines, the last one the job's end with its per-task losses
    assert (
        "succeeded 100%" in result.output
        and "grasp " in result.output
        and "identity " in result.output
    )

    listing = run("jobs", "list", "--json", env=env)
    job = next(j for j in json.loads(listing.output) if j["model_id"] == model_id)
    assert job["status"] == "succeeded" and job["config"]["name"] == "from-the-cli"
    assert job["id"] in run("jobs", "list", env=env).output
    shown = run("jobs", "show", job["id"], env=env)
    assert shown.exit_code == 0 and f'"model_id": "{model_id}"' in shown.output
    watched = run("jobs", "watch", job["id"], env=env)
    assert watched.exit_code == 0 and watched.output.strip().splitlines()[-1] == model_id
    assert "has already ended" in one_line_error(
        cancel := run("jobs", "cancel", job["id"], env=env)
    )
    assert cancel.exit_code == EXIT_REFUSED

    assert model_id in run("models", "list", env=env).output
    assert f'"id": "{model_id}"' in run("models", "show", model_id, "--json", env=env).output
    promoted = run("models", "promote", model_id, env=env)
    assert promoted.exit_code == 0 and f"model {model_id} promoted" in promoted.output
    assert (
        "* "
        in [
            line for line in run("models", "list", env=env).output.splitlines() if model_id in line
        ][0]
    )


def test_models_show_says_what_a_model_is_a_function_of_and_whether_its_recipe_reproduces(live):
    """`models show` answers a model's provenance and says it in words, with its reproducibility
    check: models of its recipe stored beside it (here by hand) with its
    weights, then with others."""
    from curiosity.service.config import Settings
    from curiosity.service.models import registry
    from curiosity.service.storage.db import Database

    env = as_client(live)
    trained = run(
        "train",
        "--preset",
        "tiny",
        "--stage1-iters",
        "2",
        "--stage2-cycles",
        "1",
        "--batch-size",
        "4",
        "--grasp-distill-steps",
        "2",
        "--no-evaluate",
        "--seed",
        "3",
        env=env,
    )
    model_id = trained.output.strip().splitlines()[-1]
    shown = run("models", "show", model_id, "--json", env=env)
    assert shown.exit_code == 0, shown.output
    model = json.loads(shown.stdout)
    p = model["provenance"]
    assert p["seed"] == 3 and p["records"] == 24 and len(p["dataset_fingerprint"]) == 64
    assert p["code_version"] == __version__ and p["threads"] == model["config"]["threads"]
    assert model["reproducibility"]["status"] == "unique"
    assert (
        f"provenance: dataset {p['dataset_fingerprint'][:16]} (24 records), seed 3" in shown.stderr
    )
    assert "no other model of this recipe" in shown.stderr

    db = Database(Settings(data_dir=live.data_dir, auto_migrate=False))

    def store(other: str, weights: str) -> None:
        with db.session() as session:
            registry.add_model(
                session,
                id=other,
                preset="cpu",
                config=model["config"],
                metrics={"provenance": p | {"weights_sha256": weights}},
            )

    store("same-weights", p["weights_sha256"])
    assert (
        f"the same weights as {model_id}, of the same recipe"
        in run("models", "show", "same-weights", env=env).stdout
    )
    store("other-weights", "0" * 64)
    db.dispose()
    flagged = run("models", "show", model_id, "--json", env=env)
    assert json.loads(flagged.stdout)["reproducibility"] | {"recipe": None} == {
        "status": "differs",
        "recipe": None,
        "same_weights": ["same-weights"],
        "other_weights": ["other-weights"],
    }
    assert "NOT REPRODUCIBLE: other-weights, of the same recipe" in flagged.stderr
    assert (
        "NOT REPRODUCIBLE: other-weights" in run("models", "show", model_id, env=env).stdout
    )  # said by default too


def test_models_show_prints_tables_and_verdicts_and_json_when_asked(live):
    """A model evaluated on a few held-out objects (stored as a job stores it): its table, the
    verdicts in words (what could not be computed, and every loss), heads and verification; not
    the server's JSON, which --json prints."""
    from curiosity.service.config import Settings
    from curiosity.service.models import registry
    from curiosity.service.storage.db import Database
    from tests.cli.test_verdicts import DEMO_LIKE, few_objects_metrics

    metrics = few_objects_metrics() | {
        "validation_heads": {"grasp_n": 40, "grasp_auc": None, "push_rmse": [0.0123] * 5}
    }
    metrics["comparisons"]["thumbnail"] = DEMO_LIKE["comparisons"]["random_init"]
    db = Database(Settings(data_dir=live.data_dir, auto_migrate=False))
    with db.session() as session:
        registry.add_model(
            session,
            id="shown-model",
            name="few",
            preset="cpu",
            config={},
            metrics=metrics,
            verification={
                "embed_ort_vs_torch": 2e-6,
                "grasp_ort_vs_torch": 3e-7,
                "grasp_dense_vs_patches": 4e-7,
                "tolerance": 1e-4,
            },
            artifacts={},
        )
    db.dispose()
    shown = run("models", "show", "shown-model", env=as_client(live))
    assert shown.exit_code == 0, shown.output
    out = shown.stdout
    assert out.startswith("model shown-model · name few · preset cpu")
    assert (
        "held-out objects: 3 objects, 6 queries" in out
        and "ours (trained)" in out
        and "random-init root" in out
    )
    assert (
        "ours vs random-init root on category mAP: NOT COMPUTED: no held-out category has two or "
        "more of the 3 held-out objects"
    ) in out
    assert (
        "ours LOSES TO 8x8 thumbnail on category recall@1: -0.029 [-0.054, -0.005] (paired, 95%)"
        in out
    )
    assert (
        "validation grasps" in out
        and "x start 12.3 mm" in out
        and "every validation grasp had the same outcome" in out
    )
    assert "export verified: embed ORT vs torch 2.0e-06" in out
    assert "provenance: not recorded" in out
    assert (
        not out.lstrip().startswith("{")
        and not re.search(r"\b(nan|None)\b", out)
        and len(out.splitlines()) < 60
    )
    as_json = run("models", "show", "shown-model", "--json", env=as_client(live))
    model = json.loads(as_json.stdout)
    assert (
        model["metrics"]["comparisons"]["random_init"]["category"]["mAP"]["verdict"]
        == "not computed"
    )


def test_keys_are_made_by_the_server(live):
    env = as_client(live)
    made = run(
        "keys", "create", "--scopes", "infer", "--name", "viewer", "--server", live.url, env=env
    )
    assert made.exit_code == 0, made.output
    secret = made.output.strip().splitlines()[-1]
    with live.client() as c:
        assert c.get("/models", headers={"Authorization": f"Bearer {secret}"}).status_code == 200
        line = [
            row
            for row in run("keys", "list", "--server", live.url, env=env).output.splitlines()
            if "viewer" in row
        ][0]
        key_id = line.split("\t")[0]
        assert secret not in line and line.split("\t")[2] == "infer"
        assert run("keys", "revoke", key_id, "--server", live.url, env=env).exit_code == 0
        assert c.get("/models", headers={"Authorization": f"Bearer {secret}"}).status_code == 401
    # a key without the admin scope may not make keys
    refused = run(
        "keys", "create", "--scopes", "admin", "--server", live.url, env=as_client(live, secret)
    )
    assert refused.exit_code == EXIT_REFUSED and "401" in one_line_error(refused)


def test_the_local_form_names_the_data_directory(tmp_path):
    result = run("keys", "create", "--scopes", "ingest", "--data-dir", str(tmp_path / "elsewhere"))
    assert result.exit_code == 0
    assert (
        str((tmp_path / "elsewhere").resolve()) in result.output and "created now" in result.output
    )


def test_keys_go_to_the_server_that_curiosity_server_names(live, tmp_path, monkeypatch):
    """CURIOSITY_SERVER is where `keys` go, as every client command: nothing is written here."""
    monkeypatch.chdir(tmp_path)
    made = run("keys", "create", "--scopes", "ingest", "--name", "robot-env", env=as_client(live))
    assert made.exit_code == 0, made.output
    assert f"on {live.url}" in made.stderr and not (tmp_path / "curiosity-data").exists()
    with live.client() as c:
        assert (
            c.get("/stats", headers={"Authorization": f"Bearer {made.stdout.strip()}"}).status_code
            == 200
        )
    assert "robot-env" in run("keys", "list", env=as_client(live)).output
    # --data-dir on the command line comes before the environment's server: that
    # directory's database
    local = run(
        "keys",
        "create",
        "--scopes",
        "ingest",
        "--data-dir",
        str(tmp_path / "boot"),
        env=as_client(live),
    )
    assert local.exit_code == 0 and str((tmp_path / "boot").resolve()) in local.stderr
    both = run(
        "keys",
        "create",
        "--scopes",
        "ingest",
        "--server",
        live.url,
        "--data-dir",
        str(tmp_path / "x"),
        env=as_client(live),
    )
    assert (
        both.exit_code == EXIT_USAGE and "give one" in both.output and not (tmp_path / "x").exists()
    )


def test_keys_with_no_server_and_no_data_directory_make_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args in (["create", "--scopes", "ingest"], ["list"], ["revoke", "1"]):
        result = run("keys", *args)
        assert result.exit_code == EXIT_USAGE, result.output
        assert "no data directory at" in one_line_error(result) and "--server URL" in result.output
    assert list(tmp_path.iterdir()) == []


def test_local_errors_are_one_line(tmp_path):
    result = run("keys", "revoke", "999", "--data-dir", str(tmp_path))
    assert result.exit_code == EXIT_REFUSED and "no key with id 999" in one_line_error(result)


def test_a_bad_scope_is_bad_usage(tmp_path):
    result = run("keys", "create", "--scopes", "bogus", "--data-dir", str(tmp_path / "d"))
    assert (
        result.exit_code == EXIT_USAGE
        and "bogus" in result.output
        and "choose from" in result.output
    )
    assert not (tmp_path / "d").exists()


def test_server_errors_are_one_line(live):
    result = run("study", "--server", live.url, "--key", "not-a-key")
    assert result.exit_code == EXIT_REFUSED and "401" in one_line_error(result)
    result = run("jobs", "show", "nope", env=as_client(live))
    assert result.exit_code == EXIT_REFUSED and "no job" in one_line_error(result)
    result = run("jobs", "list", "--server", f"http://127.0.0.1:{free_port()}", "--key", "k")
    assert result.exit_code == EXIT_UNREACHABLE and "cannot reach" in one_line_error(result)


def test_help_shows_defaults_and_environment_variables():
    out = runner.invoke(app, ["serve", "--help"], env={"COLUMNS": "200"}).output
    assert "CURIOSITY_PORT" in out and "8000" in out and "CURIOSITY_DATA_DIR" in out
    out = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"}).output
    assert "CURIOSITY_KEY" in out and "CURIOSITY_SERVER" in out and "http://127.0.0.1:8000" in out


def test_help_lists_the_presets_and_flags_take_no_value():
    from curiosity.service.jobs.presets import PRESETS

    for command in ("train", "study"):
        out = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}).output
        assert "Training preset: " + ", ".join(PRESETS) in out, out
    assert "--workers" in runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"}).output
    version = [
        line
        for line in runner.invoke(app, ["--help"], env={"COLUMNS": "200"}).output.splitlines()
        if "--version" in line
    ]
    assert len(version) == 1 and "<bool>" not in version[0] and "Print the version" in version[0]


def test_serve_on_a_port_in_use_is_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "curiosity.cli",
                "serve",
                "--data-dir",
                str(tmp_path),
                "--port",
                str(port),
                "--grpc-port",
                str(free_port()),
            ],
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "CURIOSITY_START_WORKER": "false"},
        )
    assert out.returncode == EXIT_REFUSED and out.stdout == ""
    assert out.stderr.strip().splitlines() == [
        f"curiosity: REST port 127.0.0.1:{port} is in use (choose another with "
        "--port or CURIOSITY_PORT)"
    ]


def test_robot_takes_its_server_from_the_environment_and_needs_none_with_grpc(live, tmp_path):
    sent = run(
        "robot", "--views", "1", "--spool", str(tmp_path / "a"), env=as_client(live)
    )  # CURIOSITY_SERVER
    assert sent.exit_code == 0, sent.output
    grpc = run(
        "robot",
        "--key",
        ADMIN_KEY,
        "--grpc",
        live.grpc_target,
        "--views",
        "1",
        "--seed",
        "1",
        "--spool",
        str(tmp_path / "b"),
    )
    assert grpc.exit_code == 0, grpc.output
    with live.client() as c:
        robots = c.get("/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}).json()["robots"]
    assert {"sim-0", "sim-1"} <= set(robots), robots


@pytest.mark.parametrize(
    "args, words",
    [
        (["--server", "http://127.0.0.1:1"], "nothing to collect"),
        (["--grasps", "1"], "where to send"),
        (["--grpc", "127.0.0.1:1", "--grasps", "1", "--policy", "greedy"], "asks a grasp map"),
    ],
)
def test_robot_bad_usage_is_exit_2(args, words):
    result = run("robot", "--key", "k", *args)
    assert result.exit_code == EXIT_USAGE and words in result.output, result.output


def test_no_noise_at_start(live, tmp_path):
    """What a person watches carries no library chatter: not gRPC's fork line or kombu's missing
    host from `curiosity serve` and its worker, not PyBullet's build time
    from each robot process."""
    import time

    deadline = time.monotonic() + 120
    while "ready." not in (log := live.log_path.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert "ready." in log  # the worker came up and said so, into the same log
    for noise in (
        "fork_posix",
        "skipping fork() handlers",
        "No hostname was supplied",
        "SecurityWarning",
        "[tasks]",
    ):  # the last two: Celery's warning about root and its banner
        assert noise not in log, noise
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "curiosity.cli",
            "robot",
            "--server",
            live.url,
            "--key",
            ADMIN_KEY,
            "--views",
            "2",
            "--workers",
            "2",
            "--seed",
            "5",
            "--spool",
            str(tmp_path / "spool"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "pybullet build time" not in out.stdout + out.stderr and "created 2" in out.stderr


def test_sigterm_stops_serve_through_its_cleanup(tmp_path):
    """SIGTERM (what a supervisor sends): requests finish, the store processes and the local
    worker stop with the server, and it exits 0 without leaked-semaphore warnings."""
    import psutil

    srv = Server(tmp_path).start()
    children = psutil.Process(srv.proc.pid).children(recursive=True)
    assert len(children) >= 3, children  # two store processes and the worker
    srv.proc.send_signal(signal.SIGTERM)
    assert srv.proc.wait(30) == 0
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, alive
    log = srv.log_path.read_text()
    assert "leaked semaphore" not in log and "Traceback" not in log, log[-2000:]
