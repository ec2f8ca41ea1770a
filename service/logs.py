"""Logging for every process (API, store processes, workers): text or JSON lines on stderr, each
line carrying what it is about (`request_id`, `job_id`, `model_id`) where that is known.

The request or job being handled is held in context variables (`request_id` set by the API's
middleware, `job_id` by the worker around a job); `model_id` comes with the record
(`log.info(..., extra={"model_id": ...})`). Libraries that talk at every job (alembic's plugin and
migration lines, FAISS's loader) are turned down to warnings."""

import contextvars
import json
import logging
import sys
import time

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)
job_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("job_id", default=None)

CONTEXT = ("request_id", "job_id", "model_id")
QUIET = ("alembic", "faiss.loader", "faiss")


class ContextFilter(logging.Filter):
    """Put the context variables on each record (an explicit `extra` wins)."""

    def filter(self, record: logging.LogRecord) -> bool:
        for name, var in (("request_id", request_id), ("job_id", job_id)):
            if getattr(record, name, None) is None:
                setattr(record, name, var.get())
        if not hasattr(record, "model_id"):
            record.model_id = None
        return True


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        out |= {
            name: getattr(record, name)
            for name in CONTEXT
            if getattr(record, name, None) is not None
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class TextFormatter(logging.Formatter):
    def __init__(self):
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        about = " ".join(
            f"{name}={getattr(record, name)}"
            for name in CONTEXT
            if getattr(record, name, None) is not None
        )
        return f"{line} [{about}]" if about else line


def configure(log_format: str = "text", level: str = "INFO") -> None:
    """One handler on the root logger, for this process; uvicorn's and Celery's
    loggers go through it."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if log_format == "json" else TextFormatter())
    handler.addFilter(ContextFilter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "celery", "celery.task"):
        lib = logging.getLogger(name)
        lib.handlers, lib.propagate = [], True
    for name in QUIET:
        logging.getLogger(name).setLevel(logging.WARNING)
