"""The production topology run: scripts/topology.py starts what docker-compose.yml declares, as
processes on this machine (a fresh PostgreSQL database, Redis with this run's own queue, an S3
server with a fresh bucket, two API processes, two workers, Flower), runs the demo's loop against
it as a client (its training job on two ranks, one on each worker) and removes everything after.
The loop is marked `topology` (`pytest -m topology` runs it alone, `-m "not topology"` leaves it
out); about two minutes on 2 cores. The Redis clean-up is also tested alone, in seconds."""

import os
import subprocess
import sys

import pytest

from scripts.topology import REDIS_URL, Topology, run_loop

# a consumer of the queue that dies (os._exit, as kill -9 would) after a delivery, before its ack
DIES_UNACKED = """
import os, sys
from kombu import Connection
with Connection(sys.argv[1]) as conn:
    q = conn.SimpleQueue(sys.argv[2])
    q.put({"job": sys.argv[2]})
    q.get(timeout=10)
    os._exit(0)
"""


@pytest.fixture(scope="module")
def topology(tmp_path_factory):
    """The topology, started; stopped after the module, and then nothing of it may be left: no
    process, no database, no queue keys (the bucket went with the S3 server, removed first)."""
    topology = Topology(
        tmp_path_factory.mktemp("topology"), settings={"CURIOSITY_MODEL_REFRESH_S": "0.5"}
    )
    with topology:
        yield topology
    assert topology.cleaned == {"bucket": True, "database": True, "queue": True}
    assert topology.leftovers() == {"database": False, "redis": False, "processes": False}


def test_a_message_left_unacked_by_a_killed_consumer_is_found_and_removed_for_its_run_only(
    tmp_path,
):
    """kombu keeps a delivered, unacked message in the global `unacked` hash and `unacked_index`,
    keys that do not carry the queue's name: the run's clean-up finds it by its routing key, and
    leaves another run's alone."""
    ours, other = Topology(tmp_path / "a", flower=False), Topology(tmp_path / "b", flower=False)
    try:
        for t in (ours, other):
            subprocess.run(
                [sys.executable, "-c", DIES_UNACKED, REDIS_URL, t.queue],
                check=True,
                timeout=60,
                env=os.environ.copy(),
            )
        found = ours.redis_leftovers()
        assert len(found["unacked"]) == 1, (
            found
        )  # the queue list is empty now: the message is only there
        assert ours._remove_queue()
        assert ours.redis_leftovers() == {"keys": [], "bindings": [], "unacked": []}
        assert len(other.redis_leftovers()["unacked"]) == 1
    finally:
        other._remove_queue()
        ours._remove_queue()
    assert not any(other.redis_leftovers().values())


@pytest.mark.topology
@pytest.mark.timeout(900)
def test_the_loop_over_two_api_processes_and_two_workers(topology):
    loop = run_loop(topology)
    print("\n".join(f"{seconds:6.1f} s  {name}" for name, seconds in loop.timings))
    print(loop.figures)
    assert sorted(loop.figures["ranks"].values()) == ["worker-1", "worker-2"]  # the job's two ranks
    third = loop.figures["third API process"]
    assert third == {
        "embedded": 0.0,
        "persisted": float(loop.figures["added after the index"]["images"]),
    }
