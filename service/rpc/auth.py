"""API keys on gRPC: the `authorization` metadata, checked as REST checks its header; an open
stream's key re-checked as its records come (StreamKey)."""

import asyncio
import time
from typing import cast

import grpc

from curiosity.service.errors import Forbidden, InvalidInput, Unauthorized, Unavailable
from curiosity.service.keys import KeyCache, Principal
from curiosity.service.storage.faults import storage_problem

Refusal = tuple[grpc.StatusCode, str]  # what a call is aborted with


def authorization_of(context: grpc.aio.ServicerContext) -> str | None:
    """The call's one `authorization` metadata value (None without one); InvalidInput when it
    has several, which REST refuses as well: which of them counts would be a guess."""
    # a key without the -bin suffix has its value as text
    metadata = context.invocation_metadata() or ()
    values = [cast(str, v) for k, v in metadata if k == "authorization"]
    if len(values) > 1:
        raise InvalidInput(
            "more than one authorization metadata entry: send one", field="authorization"
        )
    return values[0] if values else None


def refusal(e: Exception) -> Refusal:
    """The status for a key that is not let through, or that cannot be checked (the key store
    failed: named, without its text)."""
    if isinstance(e, InvalidInput):
        return grpc.StatusCode.INVALID_ARGUMENT, e.detail
    if isinstance(e, Unauthorized):
        return grpc.StatusCode.UNAUTHENTICATED, e.detail
    if isinstance(e, Forbidden):
        return grpc.StatusCode.PERMISSION_DENIED, e.detail
    named = storage_problem(e) or Unavailable(
        "keys cannot be checked now (an internal error, logged)"
    )
    return (
        grpc.StatusCode.RESOURCE_EXHAUSTED if named.status == 507 else grpc.StatusCode.UNAVAILABLE,
        named.detail,
    )


async def authorize(context: grpc.aio.ServicerContext, keys: KeyCache, scope: str) -> Principal:
    """The call's principal with `scope`, from the process's key cache or read (a thread); the
    call is aborted with the refusal's status otherwise."""
    authorization = authorization_of(context)
    try:
        principal = (
            keys.cached(authorization) or (await asyncio.to_thread(keys.lookup, authorization))[0]
        )
        return principal.require(scope)
    except Exception as e:  # noqa: BLE001  (each answered by its status)
        await context.abort(*refusal(e))


class StreamKey:
    """A stream's key with `scope`: read when the stream opens (`check(fresh=True)`), then
    `check()` before each record reads it again (through the process's KeyCache) once the
    principal it holds has expired, so a key revoked or stripped of the scope while the stream is
    open is refused within the cache's time."""

    def __init__(self, context: grpc.aio.ServicerContext, keys: KeyCache, scope: str):
        self.context, self.keys, self.scope, self.expires = context, keys, scope, float("-inf")

    async def check(self, fresh: bool = False) -> Refusal | None:
        if time.monotonic() < self.expires and not fresh:
            return None
        try:
            principal, self.expires = await asyncio.to_thread(
                self.keys.lookup, authorization_of(self.context), fresh
            )
            principal.require(self.scope)
        except Exception as e:  # noqa: BLE001  (each answered by its status)
            self.expires = float("-inf")
            return refusal(e)
        return None
