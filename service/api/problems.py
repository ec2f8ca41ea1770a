"""Every error as application/problem+json (RFC 9457), naming the problem and the field."""

import logging
from functools import lru_cache

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from curiosity.service.errors import InternalError, ProblemError, TooManyRequests
from curiosity.service.storage.faults import STORAGE_ERRORS, storage_problem

PROBLEM = "application/problem+json"
HTTP_TITLES = {
    400: "Bad request",
    404: "Not found",
    405: "Method not allowed",
    413: "Payload too large",
}
log = logging.getLogger("curiosity.api")


def slug(title: str) -> str:
    return title.lower().replace(" ", "-")


def type_uri(title: str) -> str:
    """A problem's `type`: a path on this service that names it and answers what it means
    (GET /problems/{slug}); RFC 9457 resolves it against the request's URL."""
    return "/problems/" + slug(title)


@lru_cache(maxsize=1)
def catalogue() -> dict[str, dict]:
    """Every problem this service answers, by its slug: title, status and what it means (the
    error classes and Starlette's own answers; built once)."""

    def entry(title: str, status: int, meaning: str) -> dict:
        return {
            "type": type_uri(title),
            "title": title,
            "status": status,
            "meaning": " ".join(meaning.split()),
        }

    out, pending = {}, [ProblemError]
    while pending:
        cls = pending.pop()
        pending.extend(cls.__subclasses__())
        out[slug(cls.title)] = entry(
            cls.title, cls.status, (cls.__doc__ or "").strip() or WHY.get(cls.status, cls.title)
        )
    for status, title in HTTP_TITLES.items():  # Starlette's own (an unknown path, a wrong method)
        out.setdefault(slug(title), entry(title, status, WHY.get(status, title)))
    return dict(sorted(out.items()))


def problem(
    status: int, title: str, detail: str, errors: list[dict] | None = None, headers=None
) -> JSONResponse:
    body = {"type": type_uri(title), "title": title, "status": status, "detail": detail}
    if errors:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def _field(loc) -> str:
    # ("query", "limit") -> "limit"; ("body", "record", "u") -> "record.u"
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or "request"


def install(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(_: Request, exc: ProblemError):
        headers = None
        if exc.status == 401:
            headers = {"WWW-Authenticate": "Bearer"}
        elif isinstance(exc, TooManyRequests):
            headers = {"Retry-After": str(exc.retry_after_s)}
        elif exc.status == 408:
            headers = {"Connection": "close"}
        return problem(exc.status, exc.title, exc.detail, exc.errors, headers)

    async def _unexpected(_: Request, exc: Exception):
        # a storage fault is a 507 or a 503 by name; anything else a 500 problem,
        # its cause in the log
        named = storage_problem(exc)
        if named is None:
            log.error("unexpected %s", type(exc).__name__, exc_info=exc)
            named = InternalError("an internal error (logged)")
        return problem(named.status, named.title, named.detail)

    # what the database and blob store raise, answered where the route raised it (Starlette's
    # handler of last resort, for Exception, re-raises after answering, and the server then closes
    # the connection: a client would lose its connection to a database outage)
    for kind in (*STORAGE_ERRORS, Exception):
        app.add_exception_handler(kind, _unexpected)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        # FastAPI's own handler echoes the input back, and a NaN in it makes that answer a 500
        errors = [{"field": _field(e["loc"]), "message": e["msg"]} for e in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return problem(422, "Invalid input", detail, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        return problem(
            exc.status_code,
            HTTP_TITLES.get(exc.status_code, "Error"),
            str(exc.detail),
            headers=exc.headers,
        )


# --- the OpenAPI side: which errors a route answers, documented as problem+json -------------------

WHY = {
    401: "No key, or an unknown or revoked one (`Authorization: Bearer <key>`)",
    403: "The key lacks the scope this route needs",
    404: "No such resource",
    408: (
        "The request body did not arrive within CURIOSITY_BODY_TIMEOUT_S: the connection is closed"
    ),
    409: "Conflicts with what is stored",
    413: "The request body is over CURIOSITY_MAX_BODY_BYTES",
    415: "Not multipart/form-data",
    422: "Invalid input; `errors` names each bad field",
    429: (
        "This key has CURIOSITY_MAX_QUEUED_JOBS_PER_KEY jobs queued or running: try again "
        "after Retry-After"
    ),
    500: "An internal error (its cause is in the server's log)",
    503: (
        "Not available now (no model promoted, its index being built, or a store process "
        "lost): try again"
    ),
    507: "The database or the blob store is out of space: nothing of the request was stored",
}


def errors(*statuses: int, **why: str) -> dict:
    """`responses=` for a route: each status answered as problem+json, with its reason (`why`
    overrides one, e.g. `s409="..."`)."""
    ref = {"$ref": "#/components/schemas/Problem"}
    return {
        s: {"description": why.get(f"s{s}", WHY[s]), "content": {PROBLEM: {"schema": ref}}}
        for s in statuses
    }


AUTH = (401, 403)  # every route behind a key


def add_schemas(spec: dict, *models) -> dict:
    """Put pydantic models the routes name by reference (Problem, the multipart and JSON bodies
    that routes read themselves) into the spec's components."""
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    for model in models:
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))
        schemas[model.__name__] = schema
    return spec


def every_answer(spec: dict) -> dict:
    """The problems any route can answer whatever it does, documented on each operation: 500 on
    all; 408 and 413 on those with a body (the body's own bounds); 507 on those that write."""
    ref = {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for operations in spec.get("paths", {}).values():
        for method, operation in operations.items():
            statuses = [500]
            if "requestBody" in operation:
                statuses += [408, 413]
            if method in ("post", "put", "patch", "delete"):
                statuses.append(507)
            answers = operation.setdefault("responses", {})
            for status in statuses:
                answers.setdefault(str(status), {"description": WHY[status], "content": ref})
    return spec


def problems_only(spec: dict) -> dict:
    """FastAPI documents its own 422 (HTTPValidationError) on every route with parameters; this
    service answers every 422 as a Problem, so the document says that instead."""
    problem = {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for operations in spec.get("paths", {}).values():
        for operation in operations.values():
            answer = operation.get("responses", {}).get("422")
            if answer and "HTTPValidationError" in str(answer.get("content", {})):
                answer["content"] = problem
                answer["description"] = WHY[422]
    schemas = spec.get("components", {}).get("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    return spec
