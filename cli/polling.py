"""Waiting for the service to finish something, over the API: the one loop that the CLI, the demo,
the benchmarks and the tests poll with."""

import itertools
import json
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import httpx

from curiosity.service.jobs.lifecycle import TERMINAL


def ended(job: dict) -> bool:
    return job["status"] in TERMINAL


def wait_until(
    fetch: Callable[[], Any],
    done: Callable[[Any], bool],
    *,
    timeout: float | None = None,
    interval: float = 0.5,
    on_poll: Callable[[Any], None] | None = None,
) -> Any:
    """Call `fetch` every `interval` seconds until `done` holds for what it returned; that value.
    TimeoutError after `timeout` seconds (None: wait for ever); `on_poll` sees every value."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        state = fetch()
        if on_poll is not None:
            on_poll(state)
        if done(state):
            return state
        if deadline is not None and time.monotonic() > deadline:
            raise TimeoutError(f"still waiting after {timeout} s: {state}")
        time.sleep(interval)


def wait_job(
    client: httpx.Client,
    job_id: str,
    *,
    done: Callable[[dict], bool] = ended,
    timeout: float | None = None,
    interval: float = 0.5,
    headers: dict | None = None,
    on_poll: Callable[[dict], None] | None = None,
) -> dict:
    """GET /jobs/{id} until `done` (by default: the job has ended); the job as last read."""
    fetch = lambda: client.get(f"/jobs/{job_id}", headers=headers).json()  # noqa: E731
    return wait_until(fetch, done, timeout=timeout, interval=interval, on_poll=on_poll)


def sse_events(lines: Iterable[str]) -> Iterator[tuple[int | None, str, dict]]:
    """(id, event, data) of each server-sent event in `lines` (comments, the
    server's pings, skipped)."""
    block: dict[str, str] = {}
    for line in itertools.chain(lines, [""]):  # a last block with no blank line after it ends too
        if line:
            if not line.startswith(":"):
                name, _, value = line.partition(":")
                block[name] = value.removeprefix(" ")
            continue
        if "data" in block:
            yield (
                (int(block["id"]) if "id" in block else None),
                block.get("event", "message"),
                json.loads(block["data"]),
            )
        block = {}


def job_events(
    client: httpx.Client, job_id: str, after: int = 0
) -> Iterator[tuple[int, str, dict]]:
    """(seq, type, data) of each of the job's events after `after`, as they happen, until it has
    ended (GET /jobs/{id}/events, server-sent events; a cut stream is picked
    up where it stopped)."""
    while True:
        try:
            with client.stream(
                "GET",
                f"/jobs/{job_id}/events",
                params={"after": after},
                timeout=httpx.Timeout(60.0),
            ) as r:  # the server pings every 15 s
                r.raise_for_status()
                for seq, type_, data in sse_events(r.iter_lines()):
                    after = seq if seq is not None else after
                    yield after, type_, data
            return
        except (httpx.TransportError, httpx.RemoteProtocolError):
            time.sleep(1.0)
