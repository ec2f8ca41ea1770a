"""A durable outbox: a record is written here before it is sent and leaves only
when the server acks it.

One SQLite file in a directory. `pending` holds whole records (JSON and images) in the order they
were put; an ack moves the record's id into `done` with its status and drops its images. So after
a crash or a server outage the robot sends exactly what was never acked, and `done` tells a
restarted robot which records it no longer needs to collect. Commits are synchronous (FULL): a
record the robot was told is spooled survives a power cut too.

Also usable without a directory (in memory) for one-shot sends that need no durability.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterable
from pathlib import Path

from curiosity.robot.records import Record

DELIVERED = ("created", "duplicate")
REJECTED = ("conflict", "invalid")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS pending (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    record TEXT NOT NULL,
    spooled_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS pending_images (
    record_id TEXT NOT NULL,
    n INTEGER NOT NULL,
    role TEXT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (record_id, n)
);
CREATE TABLE IF NOT EXISTS done (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    record TEXT,
    acked_at REAL NOT NULL
);
"""


class Spool:
    FILENAME = "spool.sqlite3"

    def __init__(self, directory: str | Path | None):
        if directory is None:
            self.path = None
            target = ":memory:"
        else:
            Path(directory).mkdir(parents=True, exist_ok=True)
            self.path = Path(directory) / self.FILENAME
            target = str(self.path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            target, check_same_thread=False, isolation_level=None, timeout=30
        )
        with self._lock:
            if self.path is not None:
                self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Spool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writing -----------------------------------------------------------------------------------
    def put(self, record: Record) -> bool:
        """Stores the record for sending; False (and nothing changes) when its
        id is already known."""
        with self._lock, self._db:
            self._db.execute("BEGIN IMMEDIATE")
            if self._known(record.id):
                return False
            self._db.execute(
                "INSERT INTO pending (id, kind, record, spooled_at) VALUES (?, ?, ?, ?)",
                (record.id, record.kind, record.json_bytes().decode(), time.time()),
            )
            self._db.executemany(
                "INSERT INTO pending_images (record_id, n, role, data) VALUES (?, ?, ?, ?)",
                [(record.id, n, im.role, im.data) for n, im in enumerate(record.images)],
            )
            return True

    def ack(self, record_id: str, status: str, reason: str = "") -> None:
        """The server answered for this record: it leaves `pending` (delivered
        or rejected for good)."""
        if status not in DELIVERED + REJECTED:
            raise ValueError(f"not a final status: {status!r}")
        with self._lock, self._db:
            self._db.execute("BEGIN IMMEDIATE")
            row = self._db.execute(
                "SELECT kind, record FROM pending WHERE id = ?", (record_id,)
            ).fetchone()
            if row is None:
                return  # acked before (a resent record's second ack)
            kind, text = row
            self._db.execute(
                "INSERT OR REPLACE INTO done (id, kind, status, reason, record, acked_at) VALUES "
                "(?, ?, ?, ?, ?, ?)",
                (
                    record_id,
                    kind,
                    status,
                    reason,
                    text if status in REJECTED else None,
                    time.time(),
                ),
            )
            self._db.execute("DELETE FROM pending WHERE id = ?", (record_id,))
            self._db.execute("DELETE FROM pending_images WHERE record_id = ?", (record_id,))

    # -- reading -----------------------------------------------------------------------------------
    def pending(self, limit: int = 64, after_seq: int = 0) -> list[tuple[int, Record]]:
        """The oldest unacked records, with their spool sequence numbers."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seq, id, record FROM pending WHERE seq > ? ORDER BY seq LIMIT ?",
                (after_seq, limit),
            ).fetchall()
            out = []
            for seq, rid, text in rows:
                images = self._db.execute(
                    "SELECT role, data FROM pending_images WHERE record_id = ? ORDER BY n", (rid,)
                ).fetchall()
                out.append(
                    (seq, Record.from_json(json.loads(text), [(r, bytes(d)) for r, d in images]))
                )
            return out

    def pending_count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM pending").fetchone()[0]

    def status(self, record_id: str) -> str | None:
        """'pending', a final status, or None when this spool never saw the id."""
        with self._lock:
            if self._db.execute("SELECT 1 FROM pending WHERE id = ?", (record_id,)).fetchone():
                return "pending"
            row = self._db.execute("SELECT status FROM done WHERE id = ?", (record_id,)).fetchone()
            return row[0] if row else None

    def known(self, ids: Iterable[str]) -> set[str]:
        """Which of these ids are pending or done here."""
        ids = list(ids)
        found: set[str] = set()
        with self._lock:
            for i in range(0, len(ids), 500):
                chunk = ids[i : i + 500]
                marks = ",".join("?" * len(chunk))
                for table in ("pending", "done"):
                    found.update(
                        r[0]
                        for r in self._db.execute(
                            f"SELECT id FROM {table} WHERE id IN ({marks})", chunk
                        )
                    )
        return found

    def done_counts(self) -> dict[str, dict[str, int]]:
        """{kind: {status: n}} over everything acked through this spool."""
        out: dict[str, dict[str, int]] = {}
        with self._lock:
            for kind, status, n in self._db.execute(
                "SELECT kind, status, COUNT(*) FROM done GROUP BY kind, status"
            ):
                out.setdefault(kind, {})[status] = n
        return out

    def rejected(self) -> list[tuple[str, str, str]]:
        """(id, status, reason) of records the server refused for good."""
        with self._lock:
            return self._db.execute(
                "SELECT id, status, reason FROM done WHERE status IN ('conflict', 'invalid') "
                "ORDER BY acked_at"
            ).fetchall()

    def _known(self, record_id: str) -> bool:
        return bool(
            self._db.execute("SELECT 1 FROM pending WHERE id = ?", (record_id,)).fetchone()
            or self._db.execute("SELECT 1 FROM done WHERE id = ?", (record_id,)).fetchone()
        )
