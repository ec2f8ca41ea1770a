"""Celery tasks: thin, ids in, the work in workers.runner."""

from service.jobs.broker import RUN_JOB
from workers.app import app


@app.task(name=RUN_JOB)
def run_job(job_id: str) -> str:
    from workers.runner import run_job as run

    return run(job_id)
