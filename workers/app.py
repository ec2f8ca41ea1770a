"""The one Celery app of the workers: `celery -A curiosity.workers.app worker`,
or `curiosity worker`."""

import signal

from celery.exceptions import WorkerShutdown
from celery.signals import worker_ready
from celery.worker import state

from curiosity.service.config import get_settings
from curiosity.service.jobs.broker import make_celery

app = make_celery(get_settings())
app.conf.include = ["curiosity.workers.tasks"]


@worker_ready.connect
def _stop_at_once_when_idle(**_) -> None:
    """SIGTERM stops an idle worker at once. Celery's warm shutdown is noticed between two polls of
    the broker, and the embedded default's folder transport polls for 2 s at a time; with no job
    running or reserved there is nothing to finish, so the shutdown starts where the signal finds
    the loop. A job's message taken in that instant is not lost: the job is still queued in its
    row, and the reaper sends it again (docs/design.md, "Jobs survive their workers")."""
    warm = signal.getsignal(signal.SIGTERM)
    if not callable(warm):
        return

    def on_sigterm(signum, frame) -> None:
        warm(signum, frame)  # Celery's own: the warm shutdown, noticed at its next poll
        if not state.active_requests and not state.reserved_requests:
            raise WorkerShutdown(0)

    signal.signal(signal.SIGTERM, on_sigterm)
