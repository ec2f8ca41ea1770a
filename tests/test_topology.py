"""The production topology run: scripts/topology.py starts what docker-compose.yml declares, as
processes on this machine (a fresh PostgreSQL database, Redis with this run's own queue, an S3
server with a fresh bucket, two API processes, two workers, Flower), runs the demo's loop against
it as a client and removes everything after. Marked `topology` (`pytest -m topology` runs it alone,
`-m "not topology"` leaves it out); about two minutes on 2 cores."""

import pytest

from scripts.topology import Topology, run_loop

pytestmark = [pytest.mark.topology, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def topology(tmp_path_factory):
    """The topology, started; stopped after the module, and then nothing of it may be left: no
    process, no database, no queue keys (the bucket went with the S3 server, removed first)."""
    topology = Topology(tmp_path_factory.mktemp("topology"), settings={"CURIOSITY_MODEL_REFRESH_S": "0.5"})
    with topology:
        yield topology
    assert topology.cleaned == {"bucket": True, "database": True, "queue": True}
    assert topology.leftovers() == {"database": False, "queue keys": False, "processes": False}


def test_the_loop_over_two_api_processes_and_two_workers(topology):
    loop = run_loop(topology)
    print("\n".join(f"{seconds:6.1f} s  {name}" for name, seconds in loop.timings))
    print(loop.figures)
    third = loop.figures["third API process"]
    assert third == {"embedded": 0.0, "persisted": float(loop.figures["added after the index"]["images"])}
