"""API keys over REST (admin scope): what `curiosity keys create|list|revoke --server URL` calls, so
that keys are made by the server that checks them."""

from typing import Annotated

from fastapi import APIRouter, Path, Request

from curiosity.service import keys
from curiosity.service.api.deps import ReadSessionDep, SessionDep, require
from curiosity.service.api.problems import AUTH, errors
from curiosity.service.api.schemas import KeyCreated, KeyIn, KeyList, KeyRead

router = APIRouter(tags=["keys"], dependencies=[require("admin")])


@router.post(
    "/keys",
    status_code=201,
    response_model=KeyCreated,
    summary="Create a key (its secret is answered once)",
    responses=errors(*AUTH, 422),
)
def post_key(session: SessionDep, body: KeyIn):
    row, secret = keys.create_key(session, scopes=list(body.scopes), name=body.name)
    return {**keys.to_dict(row), "secret": secret}


@router.get(
    "/keys",
    response_model=KeyList,
    summary="Every key: id, prefix, scopes, name, created, revoked",
    responses=errors(*AUTH),
)
def get_keys(session: ReadSessionDep):
    return {"items": [keys.to_dict(row) for row in keys.list_keys(session)]}


@router.delete(
    "/keys/{key_id}",
    response_model=KeyRead,
    summary=(
        "Revoke a key: refused by this server from the next request on, by other processes "
        "within CURIOSITY_KEY_CACHE_S"
    ),
    responses=errors(*AUTH, 404, 422),
)
def delete_key(
    request: Request, session: SessionDep, key_id: Annotated[int, Path(ge=1, le=2**63 - 1)]
):  # what the database stores
    row = keys.revoke_key(session, key_id=key_id)  # committed
    request.app.state.keys.forget(key_id)
    return keys.to_dict(row)
