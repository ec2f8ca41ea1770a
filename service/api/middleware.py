"""ASGI middleware: a bound on request bodies, and request timing."""

import logging
import re
import time
import uuid

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import logs, metrics
from service.errors import PayloadTooLarge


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
            from service.api.problems import problem

            response = problem(413, "Payload too large",
                               f"request body of {int(declared)} bytes is over the limit of {self.max_bytes}")
            return await response(scope, receive, send)
        seen = 0

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # raised inside the route that reads the body; its handler answers 413
                    raise PayloadTooLarge(f"request body is over the limit of {self.max_bytes} bytes")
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
                access.info("%s %s %s %.1f ms", scope["method"], scope["path"], status, 1000 * seconds)
            logs.request_id.reset(token)
