"""API keys: created with scopes, stored as hashes, checked on every request (through a short
cache), revoked by id."""

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from curiosity.service.errors import Forbidden, InvalidInput, NotFound, Unauthorized
from curiosity.service.storage.tables import ApiKey
from curiosity.service.timestamps import Timestamp, utcnow

SCOPES = ("ingest", "train", "infer", "admin")


@dataclass(frozen=True)
class Principal:
    key_id: int | None  # None for the settings' admin key
    scopes: frozenset[str]

    @property
    def owner(self) -> str:
        """Who this is, as a job's owner: "key:<id>", or "admin" for the settings' key."""
        return "admin" if self.key_id is None else f"key:{self.key_id}"

    @property
    def jobs_of(self) -> str | None:
        """Whose jobs this key may list, watch and cancel: its own (its owner), or everyone's (None)
        for an admin key."""
        return None if "admin" in self.scopes else self.owner

    def require(self, *scopes: str) -> "Principal":
        if "admin" not in self.scopes and not self.scopes.intersection(scopes):
            raise Forbidden(f"this key lacks the {' or '.join(repr(s) for s in scopes)} scope")
        return self


def _hash(secret: str) -> str:
    # keys are 256 random bits: a plain hash is enough, no slow KDF is needed
    return hashlib.sha256(secret.encode()).hexdigest()


def parse_scopes(text: str) -> list[str]:
    scopes = sorted({s.strip() for s in text.split(",") if s.strip()})
    unknown = [s for s in scopes if s not in SCOPES]
    if unknown or not scopes:
        raise InvalidInput(
            f"scopes: {', '.join(unknown) or 'none given'}; choose from {', '.join(SCOPES)}",
            field="scopes",
        )
    return scopes


def create_key(session: Session, *, scopes: list[str], name: str = "") -> tuple[ApiKey, str]:
    """A new key; the secret is returned once and only its hash is kept."""
    prefix = secrets.token_hex(4)
    secret = f"cur_{prefix}_{secrets.token_urlsafe(32)}"
    row = ApiKey(
        prefix=prefix,
        secret_hash=_hash(secret),
        scopes=",".join(parse_scopes(",".join(scopes))),
        name=name,
    )
    session.add(row)
    session.commit()
    return row, secret


def _split(scopes):
    """The stored column (comma-separated) as a list."""
    return scopes.split(",") if isinstance(scopes, str) else scopes


class KeyView(BaseModel):
    """A key as every answer shows it, never its secret: the REST routes and the CLI's listing."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    prefix: str = Field(description="The key's first characters after `cur_`, to tell keys apart")
    scopes: Annotated[list[str], BeforeValidator(_split)]
    name: str
    created_at: Timestamp
    revoked_at: Timestamp | None


def to_dict(row: ApiKey) -> dict:
    return KeyView.model_validate(row).model_dump()


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.id)))


def revoke_key(session: Session, *, key_id: int) -> ApiKey:
    row = session.get(ApiKey, key_id)
    if row is None:
        raise NotFound(f"no key with id {key_id}", field="key_id")
    row.revoked_at = row.revoked_at or utcnow()
    session.commit()
    return row


def without_lookup(authorization: str | None, admin_key: str | None) -> Principal | None:
    """What an Authorization value says without the database: the admin principal for the
    settings' key, None for a key to look up; Unauthorized if the value is missing or malformed.
    Pure CPU, so the event loop answers it without a thread."""
    if not authorization:
        raise Unauthorized("an API key is required: send 'Authorization: Bearer <key>'")
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("the Authorization header must be 'Bearer <key>'")
    if admin_key and hmac.compare_digest(token.encode(), admin_key.encode()):
        return Principal(None, frozenset({"admin"}))
    return None


def authenticate(session: Session, authorization: str | None, admin_key: str | None) -> Principal:
    """The principal behind an `Authorization: Bearer <key>` value; Unauthorized if none."""
    known = without_lookup(authorization, admin_key)
    if known is not None:
        return known
    assert authorization, "without_lookup refuses a missing header"
    token = authorization.partition(" ")[2].strip()
    row = session.scalar(select(ApiKey).where(ApiKey.secret_hash == _hash(token)))
    if row is None or row.revoked_at is not None:
        raise Unauthorized("unknown or revoked API key")
    return Principal(row.id, frozenset(row.scopes.split(",")))


class KeyCache:
    """Principals by key, each read from the database at most `ttl_s` seconds ago: what a process
    checks callers against (REST requests, gRPC calls, each record of an open gRPC stream), so that
    a caller whose key was read less than `ttl_s` ago pays no database read and no thread. A key
    revoked or changed elsewhere is refused within `ttl_s`; one revoked through this process at
    once (`forget`). Only keys that were let in are kept (at most `size`), so unknown keys cannot
    fill it; `ttl_s` 0 reads every key every time."""

    def __init__(self, db, admin_key: str | None, ttl_s: float, size: int = 4096):
        self.db, self.admin_key, self.ttl_s, self.size = db, admin_key, ttl_s, size
        self._entries: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()  # lookups run in worker threads
        self._forgotten = 0  # forget() calls: a read begun before one is not kept

    def _held(self, digest: str, now: float) -> tuple[Principal, float] | None:
        with self._lock:
            entry = self._entries.get(digest)
        return entry if entry is not None and now < entry[1] else None

    def cached(self, authorization: str | None) -> Principal | None:
        """The principal behind an Authorization value if it was read less than `ttl_s` ago, else
        None: no I/O, so an event loop may ask."""
        entry = self._held(_hash(authorization or ""), time.monotonic())
        return entry[0] if entry is not None else None

    def forget(self, key_id: int) -> None:
        """Drop what is held of key `key_id` (it was just revoked): its next use reads it again."""
        with self._lock:
            self._entries = {k: e for k, e in self._entries.items() if e[0].key_id != key_id}
            self._forgotten += 1

    def lookup(self, authorization: str | None, fresh: bool = False) -> tuple[Principal, float]:
        """The principal behind an Authorization value and the time.monotonic() until which it
        holds (read from the database now when `fresh`); Unauthorized as
        `authenticate` raises it."""
        digest, now = _hash(authorization or ""), time.monotonic()
        forgotten = self._forgotten  # before the read
        if not fresh and (entry := self._held(digest, now)) is not None:
            return entry
        with self.db.read() as session:
            entry = (
                authenticate(session, authorization, self.admin_key),
                now + self.ttl_s,
            )  # from before the read
        with self._lock:
            if forgotten != self._forgotten:  # a revocation may have committed after the read
                return entry
            if len(self._entries) >= self.size:
                self._entries = {k: e for k, e in self._entries.items() if now < e[1]}
                while len(self._entries) >= self.size:
                    self._entries.pop(next(iter(self._entries)))  # the oldest
            self._entries[digest] = entry
        return entry
