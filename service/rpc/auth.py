"""API keys on gRPC: the `authorization` metadata, checked as REST checks its header."""

import asyncio

import grpc

from service.errors import Forbidden, Unauthorized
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
