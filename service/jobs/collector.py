"""The jobs' figures on /metrics, read from the job rows at scrape time (every job whichever
worker ran it, so any API process answers the same): jobs by kind and status, ended jobs' wall
time, running training jobs' speed, and the images jobs found unreadable."""

import logging

from prometheus_client import REGISTRY
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.utils import floatToGoString

from curiosity.service import metrics
from curiosity.service.jobs import lifecycle

log = logging.getLogger("curiosity.metrics")


class JobCollector:
    """Jobs by kind and status, the duration of ended jobs, and the speed of running training jobs,
    from the job rows."""

    DURATION_BUCKETS = (
        1,
        5,
        15,
        30,
        60,
        120,
        300,
        600,
        1800,
        3600,
        4 * 3600,
        12 * 3600,
        float("inf"),
    )

    def __init__(self):
        self.db = None

    def collect(self):
        # one family, two sources: this process's gallery additions, and every job from the rows
        unreadable = CounterMetricFamily(
            "curiosity_unreadable_images",
            "Stored images found missing or undecodable, whose records were left out "
            "and named, by stage: gallery (this process's additions) or the job kind (all jobs, "
            "from the job rows)",
            labels=["stage"],
        )
        unreadable.add_metric(["gallery"], metrics.gallery_unreadable())
        if self.db is None:
            return [unreadable]
        try:
            with self.db.read() as session:
                counts, durations, speeds, by_kind = lifecycle.job_figures(session)
        except (
            Exception
        ):  # the database is down: the process's own figures are scraped all the same
            log.warning(
                "job figures left out of /metrics: the database did not answer", exc_info=True
            )
            return [unreadable]
        for kind, n in sorted(by_kind.items()):
            unreadable.add_metric([kind], n)
        jobs = GaugeMetricFamily(
            "curiosity_jobs", "Jobs by kind and status", labels=["kind", "status"]
        )
        for (kind, status), n in sorted(counts.items()):
            jobs.add_metric([kind, status], n)
        duration = HistogramMetricFamily(
            "curiosity_job_duration_seconds",
            "Wall time of ended jobs, start to end",
            labels=["kind", "status"],
        )
        for (kind, status), seconds in sorted(durations.items()):
            # bounds written as Prometheus' own histograms write them (the last one +Inf)
            buckets = [
                (floatToGoString(b), float(sum(s <= b for s in seconds)))
                for b in self.DURATION_BUCKETS
            ]
            duration.add_metric([kind, status], buckets, sum(seconds))
        steps = GaugeMetricFamily(
            "curiosity_training_steps_per_second",
            "Training steps a second of each running training job, since it started",
            labels=["job_id"],
        )
        for job_id, rate in speeds.items():
            steps.add_metric([job_id], rate)
        return [jobs, duration, steps, unreadable]


JOBS = JobCollector()
REGISTRY.register(JOBS)


def watch_jobs(db) -> None:
    """Read the job figures from this database (the API process's)."""
    JOBS.db = db
