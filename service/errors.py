"""Domain errors. Each names the problem (and the field, where there is one); REST turns them into
application/problem+json with their status, gRPC into a status code or a per-record ack."""

from pydantic import ValidationError


class ProblemError(Exception):
    status = 400
    title = "Bad request"

    def __init__(self, detail: str, *, field: str | None = None, errors: list[dict] | None = None):
        super().__init__(detail)
        self.detail = detail
        self.field = field
        self.errors = errors or ([{"field": field, "message": detail}] if field else [])

    def __reduce__(self):  # whole across processes (store processes send refusals back)
        return _rebuild, (type(self), self.detail, self.field, self.errors)


def _rebuild(cls, detail, field, errors):
    return cls(detail, field=field, errors=errors)


class InvalidInput(ProblemError):
    status = 422
    title = "Invalid input"


class NotFound(ProblemError):
    status = 404
    title = "Not found"


class BlobMissing(NotFound):
    """A blob that was stored (a record or model names it) and whose bytes are gone."""

    title = "Blob missing"


class Conflict(ProblemError):
    status = 409
    title = "Conflict"


class PayloadTooLarge(ProblemError):
    status = 413
    title = "Payload too large"


class UnsupportedMediaType(ProblemError):
    status = 415
    title = "Unsupported media type"


class Unauthorized(ProblemError):
    status = 401
    title = "Unauthorized"


class Forbidden(ProblemError):
    status = 403
    title = "Forbidden"


class RequestTimeout(ProblemError):
    status = 408
    title = "Request timeout"


class TooManyRequests(ProblemError):
    status = 429
    title = "Too many requests"
    retry_after_s = 30  # the Retry-After header of the answer


class InternalError(ProblemError):
    """Something this service did not foresee, answered for one record or request alone; the
    cause is in the server's log, never in the answer."""

    status = 500
    title = "Internal error"


class BlobCorrupt(InternalError):
    """A stored blob whose bytes do not hash to its name: never served (retrying does not help)."""

    title = "Blob corrupt"


class Unavailable(ProblemError):
    status = 503
    title = "Service unavailable"


class InsufficientStorage(ProblemError):
    status = 507
    title = "Insufficient storage"


def _field_name(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "record"


def invalid(e: ValidationError, default_field: str = "record") -> InvalidInput:
    """A pydantic error as InvalidInput naming each bad field (the input is never echoed)."""
    errors = [
        {"field": _field_name(err["loc"]) if err["loc"] else default_field, "message": err["msg"]}
        for err in e.errors()
    ]
    detail = "; ".join(f"{err['field']}: {err['message']}" for err in errors)
    return InvalidInput(detail, field=errors[0]["field"], errors=errors)
