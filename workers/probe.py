"""The worker's liveness for health checks: a thread touches a file every few seconds, also while
a job trains (the solo pool's one thread is busy then, so `celery inspect ping` gets no answer)."""

import threading
import time
from pathlib import Path


def start_probe(path: Path, interval_s: float) -> threading.Thread:
    """Touch `path` now and every `interval_s` seconds, for as long as the process lives."""
    path.parent.mkdir(parents=True, exist_ok=True)

    def run() -> None:
        while True:
            path.touch()
            time.sleep(interval_s)

    thread = threading.Thread(target=run, name="probe", daemon=True)
    thread.start()
    return thread


def probe_age(path: Path) -> float:
    """Seconds since the worker last touched `path` (what the health check compares)."""
    return time.time() - path.stat().st_mtime
