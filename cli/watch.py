"""Watching a job from the command line: a progress bar with its phase, the time left to its last
training step and the per-task losses on a terminal; a line every few seconds (and at each change
of status or phase) when the output is a log file."""

import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from curiosity.cli.api import Api
from curiosity.cli.polling import ended, wait_until


def losses_text(job: dict) -> str:
    losses = job.get("losses") or {}
    return "  ".join(
        f"{task} {value:.4g}" for task, value in losses.items() if isinstance(value, (int, float))
    )


def duration(seconds: float) -> str:
    """45 s, 3 min 20 s, 1 h 05 min."""
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def phase_text(job: dict) -> str:
    """`stage 1 (step 120 of 250, about 1 min 20 s of training left)`: what GET /jobs/{id} says of
    where the job is; empty for a job that has ended (its status says it)."""
    phase = job.get("phase")
    if not phase or phase == job["status"]:
        return ""
    details = []
    if job.get("step"):
        details.append(f"step {job['step'][0]} of {job['step'][1]}")
    if job.get("eta_s") is not None:
        details.append(f"about {duration(job['eta_s'])} of training left")
    return phase + (f" ({', '.join(details)})" if details else "")


def watch(
    api: Api, job_id: str, console: Console, interval: float = 1.0, every_s: float = 10.0
) -> dict:
    """Poll GET /jobs/{id} until the job ends; the job as last read."""
    fetch = lambda: api.get(f"/jobs/{job_id}")  # noqa: E731
    if console.is_terminal:
        columns = (
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(),
            TextColumn("{task.fields[losses]}"),
        )
        with Progress(*columns, console=console) as bars:
            bar = bars.add_task(f"job {job_id[:8]}", total=1.0, losses="")

            def show(job: dict) -> None:
                bars.update(
                    bar,
                    completed=job["progress"],
                    description=f"job {job_id[:8]} {phase_text(job) or job['status']}",
                    losses=losses_text(job),
                )

            return wait_until(fetch, ended, interval=interval, on_poll=show)
    last: dict[str, Any] = {"status": None, "phase": None, "at": 0.0}

    def line(job: dict) -> None:
        now = time.monotonic()
        changed = job["status"] != last["status"] or job.get("phase") != last["phase"]
        if changed or now - last["at"] >= every_s or ended(job):
            where = phase_text(job)
            console.print(
                f"job {job_id} {job['status']} {100 * job['progress']:.0f}%"
                + (f" {where}" if where else "")
                + f"  {losses_text(job)}".rstrip(),
                soft_wrap=True,
                highlight=False,
            )
            last.update(status=job["status"], phase=job.get("phase"), at=now)

    return wait_until(fetch, ended, interval=interval, on_poll=line)
