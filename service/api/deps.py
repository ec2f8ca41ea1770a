"""Dependencies: the deployment's parts, a session per request, and the caller's scopes.

The parts are `async def`: FastAPI runs a plain `def` dependency in its thread pool, a hop that
costs more than looking the part up."""

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from curiosity.service.config import Settings
from curiosity.service.interactions.group_commit import StorePool
from curiosity.service.keys import Principal, authenticate, without_lookup
from curiosity.service.storage.blobs import BlobStore


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.db.session() as session:
        yield session


def get_read_session(request: Request) -> Iterator[Session]:
    with request.app.state.db.read() as session:
        yield session


async def get_blobs(request: Request) -> BlobStore:
    return request.app.state.blobs


async def get_store(request: Request) -> StorePool:
    return request.app.state.store


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


SessionDep = Annotated[Session, Depends(get_session)]  # for routes that write
ReadSessionDep = Annotated[Session, Depends(get_read_session)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[StorePool, Depends(get_store)]


# the OpenAPI security scheme (the Authorize button of /docs); the header itself is read below, so
# that a malformed one is answered with what is wrong with it
bearer = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="An API key: `curiosity keys create`, POST /keys, or CURIOSITY_ADMIN_KEY",
)


def read_principal(request: Request, session: Session) -> Principal:
    """The caller's key as the database has it now, not as the process's key cache holds it:
    Unauthorized if it is unknown or revoked."""
    return authenticate(
        session, request.headers.get("authorization"), request.app.state.settings.admin_key
    )


def _look_up(request: Request) -> Principal:
    return request.app.state.keys.lookup(request.headers.get("authorization"))[0]


def require(*scopes: str):
    """A dependency that lets through a key with one of `scopes` (or admin): 401 without a key,
    403 without the scope."""

    async def check(
        request: Request, _: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)]
    ) -> Principal:
        # found before the body was read (AuthFirst), or from the header alone, or in the key
        # cache, or looked up (a thread)
        authorization = request.headers.get("authorization")
        principal = (
            getattr(request.state, "principal", None)
            or without_lookup(authorization, request.app.state.settings.admin_key)
            or request.app.state.keys.cached(authorization)
            or await run_in_threadpool(_look_up, request)
        )
        return principal.require(*scopes)

    return Depends(check)
