"""SIGTERM in a worker: Celery's warm shutdown always, and at once when no job is running or
reserved (workers/app.py), instead of at the broker's next poll."""

import os
import signal

import pytest
from celery.exceptions import WorkerShutdown
from celery.worker import state

from curiosity.workers.app import _stop_at_once_when_idle


@pytest.fixture
def celerys_handler():
    """A stand-in for the SIGTERM handler Celery installs (it starts the warm shutdown); the
    test process's own handler is put back after."""
    calls = []
    before = signal.signal(signal.SIGTERM, lambda *_: calls.append("warm"))
    yield calls
    signal.signal(signal.SIGTERM, before)


def test_an_idle_worker_starts_its_shutdown_where_the_signal_finds_it(celerys_handler):
    _stop_at_once_when_idle()
    with pytest.raises(WorkerShutdown):
        os.kill(os.getpid(), signal.SIGTERM)
    assert celerys_handler == ["warm"]


def test_a_worker_running_a_job_lets_it_finish(celerys_handler):
    _stop_at_once_when_idle()

    class Request:  # what Celery holds for a task in flight (a weak set of them)
        pass

    running = Request()
    state.active_requests.add(running)
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # no exception: the job goes on
    finally:
        state.active_requests.discard(running)
    assert celerys_handler == ["warm"]  # the warm shutdown is under way, for after the job
