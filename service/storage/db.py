"""Engine and sessions. SQLite (the embedded default) runs in WAL mode with full sync."""

import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session, sessionmaker

from curiosity.service.config import Settings
from curiosity.service.errors import NotFound

T = TypeVar("T")

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


class ReadOnlyDatabase(OSError):
    """The SQLite file cannot be written (its mode, an immutable flag, a read-only mount): a storage
    fault (503), while reads go on."""


def sqlite_writable(path: str) -> bool:
    """Whether this process may write the SQLite file (or create it, when there is none yet)."""
    return os.access(path if os.path.exists(path) else os.path.dirname(path) or ".", os.W_OK)


def make_engine(url: str, *, immediate: bool = False) -> Engine:
    """An engine for `url`. On SQLite, `immediate` engines start every transaction by taking the
    write lock (BEGIN IMMEDIATE): a transaction that reads and then writes would otherwise be
    refused at once, not queued, whenever another connection committed in between.

    SQLite opens a file it may not write read-only, for good, and a connection opened before keeps
    writing (into the WAL): so a write transaction first asks whether the file is writable, and a
    connection opened read-only is opened again once it is (and dropped on a read-only error)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": 30, "check_same_thread": False})
        on_disk = bool(path) and path != ":memory:"

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, record):
            record.info["read_only"] = on_disk and not sqlite_writable(path)
            # pysqlite's own transaction handling is off so that BEGIN (and SAVEPOINT) are ours
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        @event.listens_for(engine, "checkout")
        def _reopen_if_writable(_dbapi_conn, record, _proxy):
            if record.info.get("read_only") and sqlite_writable(path):
                raise DisconnectionError(
                    "opened while the file was read-only"
                )  # the pool opens another

        @event.listens_for(engine, "handle_error")
        def _drop_read_only(ctx):
            if getattr(ctx.original_exception, "sqlite_errorcode", None) == sqlite3.SQLITE_READONLY:
                ctx.is_disconnect = True

        @event.listens_for(engine, "begin")
        def _begin(conn):
            if immediate and on_disk and not sqlite_writable(path):
                raise ReadOnlyDatabase("the SQLite file is read-only")
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url.removeprefix("postgresql://")
    # a database host that does not answer fails a connection in seconds (libpq waits forever by
    # default), and a connection whose peer went silently away is found by keepalives, not hung on
    return create_engine(
        url,
        pool_pre_ping=True,
        pool_size=10,
        max_overflow=20,
        connect_args={
            "connect_timeout": 10,
            "keepalives": 1,
            "keepalives_idle": 30,
            "keepalives_interval": 10,
            "keepalives_count": 3,
        },
    )


def get_or_404(session: Session, table: type[T], key: str, what: str, field: str = "id") -> T:
    """The row of `table` whose primary key is `key`; NotFound ("no <what>
    with id <key>") if none."""
    row = session.get(table, key)
    if row is None:
        raise NotFound(f"no {what} with id {key}", field=field)
    return row


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def alembic_config(url: str):
    from alembic.config import Config

    cfg = Config(str(MIGRATIONS_DIR.parent / "alembic.ini"))
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    from alembic import command

    command.upgrade(alembic_config(url), revision)


class Database:
    """The engines and session factories of one deployment, built from settings.

    `session()` is for work that may write; `read()` for reads alone (on SQLite these do not wait
    for writers; on PostgreSQL the two are the same)."""

    def __init__(self, settings: Settings, write_lock=None):
        self.url = settings.resolved_database_url()
        # SQLite has one writer at a time and makes the others poll (sleeping 1, 2, 5, 10 ms ...):
        # processes that write often (the store processes) hand the turn over by a lock instead
        self.write_lock = (
            write_lock
            if write_lock is not None and self.url.startswith("sqlite")
            else nullcontext()
        )
        if settings.should_migrate():
            upgrade(self.url)
        self.engine = make_engine(self.url, immediate=True)
        self.read_engine = make_engine(self.url) if self.url.startswith("sqlite") else self.engine
        self.sessions = make_sessionmaker(self.engine)
        self.read_sessions = make_sessionmaker(self.read_engine)

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self.write_lock, self.sessions() as session:
            yield session

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self.read_sessions() as session:
            yield session

    def writable(self) -> bool:
        """Whether writes can be taken (on SQLite, whether the file is writable; /readyz)."""
        path = self.url.removeprefix("sqlite:///")
        return not self.url.startswith("sqlite:///") or path == ":memory:" or sqlite_writable(path)

    def dispose(self) -> None:
        self.engine.dispose()
        self.read_engine.dispose()
