"""Prometheus metrics, served at /metrics."""

from prometheus_client import Counter, Histogram

RECORDS = Counter("curiosity_records_total", "Interaction records received", ["kind", "status"])
REQUESTS = Histogram(
    "curiosity_http_request_seconds", "HTTP request latency", ["method", "route", "status"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
)


def count_records(outcomes) -> None:
    """Count (kind, status) pairs, where the API process learns them (not in store processes,
    whose counters nobody reads)."""
    for kind, status in outcomes:
        RECORDS.labels(kind=kind, status=status).inc()
