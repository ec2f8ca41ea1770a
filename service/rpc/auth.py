"""API keys on gRPC: the `authorization` metadata, checked as REST checks its header."""

import asyncio

import grpc

from service.errors import Forbidden, Unauthorized, Unavailable
from service.storage.faults import storage_problem
from service.keys import Principal, authenticate


async def authorize(context: grpc.aio.ServicerContext, db, settings, scope: str) -> Principal:
    metadata = dict(context.invocation_metadata() or ())

    def check() -> Principal:
        with db.read() as session:
            return authenticate(session, metadata.get("authorization"), settings.admin_key).require(scope)

    try:
        return await asyncio.to_thread(check)
    except Unauthorized as e:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, e.detail)
    except Forbidden as e:
        await context.abort(grpc.StatusCode.PERMISSION_DENIED, e.detail)
    except Exception as e:  # noqa: BLE001  (the key store failed: named, without its text)
        named = storage_problem(e) or Unavailable("keys cannot be checked now (an internal error, logged)")
        code = grpc.StatusCode.RESOURCE_EXHAUSTED if named.status == 507 else grpc.StatusCode.UNAVAILABLE
        await context.abort(code, named.detail)
