"""Prometheus metrics, served at /metrics.

What an API process sees itself (requests, inference, batches, the gallery, gRPC codes, store
processes, records) is counted where it happens. What workers do (jobs, their duration, training
speed) is read from the job rows at scrape time (curiosity.service.jobs.collector): the rows are the
record of every job whichever worker ran it, so any API process answers the same figures."""

import logging
import threading

from prometheus_client import Counter, Gauge, Histogram, Info

log = logging.getLogger("curiosity.metrics")

LATENCY = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10)

RECORDS = Counter("curiosity_records_total", "Interaction records received", ["kind", "status"])
INVALID_RECORDS = Counter(
    "curiosity_invalid_records_total",
    "Records refused, by the part of the record at fault",
    ["reason"],
)
REQUESTS = Histogram(
    "curiosity_http_request_seconds",
    "HTTP request latency",
    ["method", "route", "status"],
    buckets=LATENCY,
)
INFERENCE = Histogram(
    "curiosity_inference_seconds",
    "Inference requests (REST and gRPC) and their latency",
    ["endpoint", "outcome"],
    buckets=LATENCY,
)
EMBED_BATCH = Histogram(
    "curiosity_embed_batch_images",
    "Images per batched ONNX Runtime call of /embed",
    buckets=(1, 2, 4, 8, 16, 32, 64, 128),
)
# /graspmap's latency by image size: a map's cost grows with its pixels, so one histogram over
# all sizes would say little. The label is the smallest of these with at least the image's pixels.
GRASPMAP_SIZES = ((320, 240), (640, 480), (1280, 720), (1920, 1080))
GRASPMAP_SECONDS = Histogram(
    "curiosity_graspmap_seconds",
    "Grasp maps (REST and gRPC), the network's answer and its "
    "top grasps, by image size: the smallest of 320x240, 640x480, 1280x720, 1920x1080 "
    "with at least the image's pixels, or 'larger'",
    ["size"],
    buckets=LATENCY,
)


def size_bucket(width: int, height: int) -> str:
    """The GRASPMAP_SECONDS label of a width x height image."""
    pixels = width * height
    return next((f"{w}x{h}" for w, h in GRASPMAP_SIZES if pixels <= w * h), "larger")


GALLERY_IMAGES = Gauge("curiosity_gallery_images", "Images in the served retrieval gallery")
GALLERY_ADDED = Counter(
    "curiosity_gallery_added_images",
    "Images added to the served gallery since its index was built, "
    "by where their vectors came from: embedded here, or persisted by an API process",
    ["source"],
)
SEARCH_SECONDS = Histogram(
    "curiosity_gallery_search_seconds", "Gallery (FAISS) search latency", buckets=LATENCY
)
SERVED_MODEL = Info("curiosity_served_model", "The model this process serves")
GRPC_REQUESTS = Counter(
    "curiosity_grpc_requests_total", "gRPC calls by method and status code", ["method", "code"]
)
STORE_RESTARTS = Counter(
    "curiosity_store_process_restarts_total", "Store processes started again after one died"
)
CORRUPT_BLOBS = Counter(
    "curiosity_corrupt_blob_reads",
    "Blob reads whose bytes did not hash to their key (never "
    "served; the log names each blob, /readyz lists them)",
)

# the parts of a record an invalid one is counted by (anything else: "other"; never a client's text)
REASONS = {
    "record",
    "id",
    "kind",
    "robot_id",
    "object_id",
    "captured_at",
    "meta",
    "grasp",
    "push",
    "poke",
    "views",
    "image",
    "image_before",
    "image_after",
    "view",
    "images",
}


def reason_of(error) -> str:
    field = (getattr(error, "field", None) or "record").split(".")[0].split("[")[0]
    return field if field in REASONS else "other"


def count_records(outcomes) -> None:
    """Count each outcome by (kind, status), and invalid ones by reason, where the API process
    learns them (not in store processes, whose counters nobody reads)."""
    for o in outcomes:
        RECORDS.labels(kind=o.kind, status=o.status).inc()
        if o.status == "invalid":
            INVALID_RECORDS.labels(reason=reason_of(o.error)).inc()


_unreadable_lock = threading.Lock()
_gallery_unreadable = 0  # stored images this process's gallery additions found unreadable


def gallery_unreadable() -> int:
    return _gallery_unreadable


def count_unreadable_in_gallery(n: int) -> None:
    """Count images this process left out of its gallery additions (service/interactions/stored.py);
    jobs count theirs in their rows."""
    global _gallery_unreadable
    with _unreadable_lock:
        _gallery_unreadable += n
