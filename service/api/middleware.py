"""ASGI middleware: who is calling (before any body is read), bounds on request bodies (size and
time), security headers, and request timing."""

import asyncio
import logging
import re
import time
import uuid

from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from curiosity.service import logs, metrics
from curiosity.service.errors import PayloadTooLarge, RequestTimeout, Unauthorized
from curiosity.service.keys import KeyCache, Principal, without_lookup
from curiosity.service.storage.faults import STORAGE_ERRORS, storage_problem

# paths any caller may send a body to without a key (none of them reads one)
PUBLIC_PATHS = ("/healthz", "/readyz", "/metrics", "/docs", "/redoc", "/openapi.json")


def _has_body(headers: dict) -> bool:
    length = headers.get(b"content-length")
    return b"transfer-encoding" in headers or (length is not None and length != b"0")


async def _drain(headers: dict, receive: Receive, max_bytes: int, timeout_s: float) -> None:
    """Read and drop a request's body, as far as the bounds on any body allow, before an early
    answer (401, 503): a server that closes a socket with request bytes unread sends a TCP reset,
    which can destroy the answer in the client's buffers before it is read (HTTP servers' "lingering
    close"). A client that sent `Expect: 100-continue` has sent no body yet."""
    declared = headers.get(b"content-length")
    if headers.get(b"expect", b"").lower() == b"100-continue" or (
        declared is not None and declared.isdigit() and int(declared) > max_bytes
    ):
        return

    async def read() -> None:
        seen = 0
        while seen <= max_bytes:
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                return
            seen += len(message.get("body", b""))

    try:
        await asyncio.wait_for(read(), timeout_s)
    except TimeoutError:
        pass


class AuthFirst:
    """An unauthenticated request with a body is answered 401 before its body is parsed or stored
    (FastAPI reads and parses a route's body before its dependencies run); the body is read and
    dropped first, within the bounds on any body (`max_bytes`, `timeout_s`), so that the answer
    reaches the client. The principal found is kept in the request's state, so the route's scope
    check does not look the key up again. A request with more than one Authorization header is
    answered 400, on every route: which one is meant is not guessed (a header mapping keeps one)."""

    def __init__(
        self, app: ASGIApp, keys: KeyCache, admin_key: str | None, max_bytes: int, timeout_s: float
    ):
        self.app, self.keys, self.admin_key = app, keys, admin_key
        self.max_bytes, self.timeout_s = max_bytes, timeout_s

    def _look_up(self, authorization: str | None) -> Principal:
        return self.keys.lookup(authorization)[0]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        from curiosity.service.api.problems import problem

        headers = dict(scope["headers"])
        body = _has_body(headers)
        if sum(name == b"authorization" for name, _ in scope["headers"]) > 1:
            response = problem(
                400,
                "Bad request",
                "more than one Authorization header: send one",
                headers={"Connection": "close"} if body else None,
            )
        elif body and not scope["path"].startswith(PUBLIC_PATHS):
            value = headers.get(b"authorization")
            authorization = value.decode("latin-1") if value else None
            # a key to look up costs a thread (the database); the admin key, a bad header or a key
            # read less than the cache's time ago not
            try:
                principal = (
                    without_lookup(authorization, self.admin_key)
                    or self.keys.cached(authorization)
                    or await run_in_threadpool(self._look_up, authorization)
                )
            except Unauthorized as e:
                response = problem(
                    401,
                    e.title,
                    e.detail,
                    headers={"WWW-Authenticate": "Bearer", "Connection": "close"},
                )
            except STORAGE_ERRORS as e:  # the keys' database is down: 503 by name, the body unused
                named = storage_problem(e)
                if named is None:
                    raise
                response = problem(
                    named.status, named.title, named.detail, headers={"Connection": "close"}
                )
            else:
                scope.setdefault("state", {})["principal"] = principal
                return await self.app(scope, receive, send)
        else:
            return await self.app(scope, receive, send)
        if body:
            await _drain(headers, receive, self.max_bytes, self.timeout_s)
        await response(scope, receive, send)


class BodyTimeout:
    """A request's body must arrive within `timeout_s` of the request's start: a client that sends
    it slowly (or stops) is answered 408 and the connection closed, so none is held forever."""

    def __init__(self, app: ASGIApp, timeout_s: float):
        self.app, self.timeout_s = app, timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _has_body(dict(scope["headers"])):
            return await self.app(scope, receive, send)
        loop = asyncio.get_running_loop()
        deadline, complete = loop.time() + self.timeout_s, False

        async def timed_receive() -> Message:
            nonlocal complete
            if complete:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                raise RequestTimeout(
                    f"the request body did not arrive within {self.timeout_s:g} s"
                ) from None
            complete = message["type"] != "http.request" or not message.get("more_body", False)
            return message

        await self.app(scope, timed_receive, send)


# The dashboard's page and scripts: only its own files, no inline script or style, never framed.
DASHBOARD_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)
COMMON_HEADERS = [
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-content-type-options", b"nosniff"),
]


class SecurityHeaders:
    """Every answer: not to be framed, no referrer, no type sniffing; the dashboard's also its
    Content-Security-Policy (/docs loads Swagger UI from a CDN with an inline
    script, so not there)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope["path"]
        extra = list(COMMON_HEADERS)
        if path == "/" or path.startswith("/dashboard"):
            extra.append((b"content-security-policy", DASHBOARD_CSP.encode()))

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    h for h in extra if h[0] not in present
                ]
            await send(message)

        await self.app(scope, receive, with_headers)


class BodyLimit:
    """Counted as the body streams (chunked bodies too). FastAPI's own `max_body_size` answers a
    declared over-long body in text/plain; every error here is problem+json."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            from curiosity.service.api.problems import problem

            response = problem(
                413,
                "Payload too large",
                f"request body of {int(declared)} bytes is over the limit of {self.max_bytes}",
            )
            return await response(scope, receive, send)
        seen = 0

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # raised inside the route that reads the body; its handler answers 413
                    raise PayloadTooLarge(
                        f"request body is over the limit of {self.max_bytes} bytes"
                    )
            return message

        await self.app(scope, counting_receive, send)


access = logging.getLogger("curiosity.access")
REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


class RequestTimer:
    """Each request: an id (the client's X-Request-ID if it is a sane one, else a new one; answered
    in X-Request-ID and put on every log line of the request), its latency by route and status into
    Prometheus, and an access log line when `access_log`. (Plain ASGI: BaseHTTPMiddleware would
    wrap `receive` in a task group and turn the body limit's error into an exception group.)"""

    def __init__(self, app: ASGIApp, access_log: bool = False):
        self.app = app
        self.access_log = access_log

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500
        given = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = given if REQUEST_ID.match(given) else uuid.uuid4().hex
        token = logs.request_id.set(rid)

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            seconds = time.perf_counter() - start
            route = getattr(scope.get("route"), "path", "unmatched")
            metrics.REQUESTS.labels(scope["method"], route, str(status)).observe(seconds)
            if self.access_log:
                access.info(
                    "%s %s %s %.1f ms", scope["method"], scope["path"], status, 1000 * seconds
                )
            logs.request_id.reset(token)
