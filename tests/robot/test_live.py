"""The SDK and the simulated robot against a live `curiosity serve` (REST and
gRPC, SQLite backend)."""

import os
import signal
import subprocess
import sys
import threading
import time
import uuid

import httpx
import pytest

from curiosity.robot.cli import run_robot
from curiosity.robot.client import AuthError, Client
from curiosity.robot.records import Grasp, Image, Record
from tests.support import ADMIN_KEY, NO_WORKER, Server, png


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("robot-serve"), NO_WORKER).start()
    yield srv
    srv.stop()


def counts(srv) -> dict:
    r = httpx.get(srv.url + "/stats", headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=30)
    r.raise_for_status()
    return r.json()["counts"]


def delta(after: dict, before: dict) -> dict:
    return {k: after.get(k, 0) - before.get(k, 0) for k in ("grasp", "push", "poke", "views")}


def a_grasp(**over) -> Record:
    fields = dict(
        kind="grasp",
        robot_id="sdk-test",
        images=[Image("image", png(seed=1))],
        body=Grasp(10, 12, 45.0, True),
        object_id="box-001",
        meta={"t": 1},
    )
    return Record(**{**fields, **over})


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_acks_created_duplicate_conflict_invalid(live, transport):
    grpc_target = live.grpc_target if transport == "grpc" else None
    rec = a_grasp(id=str(uuid.uuid4()))
    with Client(live.url, ADMIN_KEY, grpc_target=grpc_target) as c:
        assert c.send(rec).status == "created"
    with Client(
        live.url, ADMIN_KEY, grpc_target=grpc_target
    ) as c:  # a fresh spool: the server dedups
        assert c.send(rec).status == "duplicate"
        assert c.send(rec).status == "duplicate"  # known to this spool: answered without sending
    with Client(live.url, ADMIN_KEY, grpc_target=grpc_target) as c:
        other = a_grasp(id=rec.id, body=Grasp(10, 12, 46.0, True))
        assert c.send(other).status == "conflict"
        broken = a_grasp(images=[Image("image", png(seed=2)[:40])])  # a truncated PNG
        ack = c.send(broken)
        assert ack.status == "invalid" and ack.reason
        assert c.spool.pending_count() == 0 and {r[1] for r in c.spool.rejected()} == {
            "conflict",
            "invalid",
        }


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_a_refused_key_is_not_retried(live, transport):
    grpc_target = live.grpc_target if transport == "grpc" else None
    with Client(live.url, "not-a-key", grpc_target=grpc_target, retry_for=30) as c:
        t = time.monotonic()
        with pytest.raises(AuthError):
            c.send(a_grasp())
        assert time.monotonic() - t < 5 and c.spool.pending_count() == 1


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_robot_delivers_every_kind(live, transport, tmp_path):
    before = counts(live)
    s = run_robot(
        live.url,
        ADMIN_KEY,
        grpc=live.grpc_target if transport == "grpc" else None,
        grasps=3,
        pushes=2,
        pokes=2,
        views=1,
        seed=100 + (transport == "grpc"),
        eval_objects=1,
        spool_dir=tmp_path / "spool",
        samples_dir=tmp_path / "samples",
        progress=False,
    )
    assert s.ok and s.delivered == {"grasp": 3, "push": 2, "poke": 2, "views": 2} and s.created == 9
    assert delta(counts(live), before) == {"grasp": 3, "push": 2, "poke": 2, "views": 2}
    assert any(p.name.startswith("grasp-") for p in (tmp_path / "samples").iterdir())
    # the same run again: nothing collected, nothing sent twice
    again = run_robot(
        live.url,
        ADMIN_KEY,
        grasps=3,
        pushes=2,
        pokes=2,
        views=1,
        seed=100 + (transport == "grpc"),
        eval_objects=1,
        spool_dir=tmp_path / "spool",
        progress=False,
    )
    assert again.ok and again.collected == {} and again.created == again.duplicate == 0
    assert delta(counts(live), before) == {"grasp": 3, "push": 2, "poke": 2, "views": 2}


def test_server_down_while_collecting_then_every_record_arrives_once(tmp_path):
    srv = Server(tmp_path / "late", NO_WORKER)
    (tmp_path / "late").mkdir()
    result = {}

    def robot():
        result["s"] = run_robot(
            srv.url,
            ADMIN_KEY,
            grpc=srv.grpc_target,
            grasps=4,
            pushes=2,
            pokes=2,
            seed=7,
            spool_dir=tmp_path / "spool",
            progress=False,
            check=False,
            retry_for=90,
        )

    thread = threading.Thread(target=robot)
    thread.start()
    time.sleep(3.0)  # the robot collects and spools; every send so far has failed
    srv.start()
    try:
        thread.join(120)
        s = result["s"]
        assert s.ok and s.retries >= 1 and s.created == 8
        assert counts(srv) == {"grasp": 4, "push": 2, "poke": 2, "views": 0}
    finally:
        srv.stop()


def test_a_killed_robot_restarted_delivers_the_rest_exactly_once(live, tmp_path):
    before = counts(live)
    args = [
        sys.executable,
        "-c",
        "from curiosity.robot.cli import robot_app; robot_app()",
        "--server",
        live.url,
        "--key",
        ADMIN_KEY,
        "--grasps",
        "8",
        "--pushes",
        "4",
        "--seed",
        "9",
        "--spool",
        str(tmp_path / "spool"),
    ]
    env = {**os.environ, "COLUMNS": "100"}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and sum(delta(counts(live), before).values()) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = sum(delta(counts(live), before).values())
    assert 3 <= partial < 12, partial  # killed mid-run
    done = subprocess.run(args, env=env, capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert delta(counts(live), before) == {"grasp": 8, "push": 4, "poke": 0, "views": 0}
