"""`curiosity export` and `curiosity import`: the interaction dataset out in a standard format
(service/exchange), and back in through the same ingest path as robots.

The export reads the configured database and blob store directly (like `curiosity worker`), so it
runs where the data is; the same export runs on a worker as a job (POST /exports). The import is
a client of a running server: every record goes through POST /interactions (or the gRPC stream)
with the SDK, so it meets the same checks and the same exactly-once: a record already stored is
answered "duplicate", and a rerun imports nothing new. A row that is not a valid record is
reported with its file and row, and the rest goes in."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from curiosity.service.config import Settings
from curiosity.service.exchange import hf, wds
from curiosity.service.exchange.export import check_format, export, total
from curiosity.service.exchange.places import Source, place_for
from curiosity.service.exchange.records import Selection
from curiosity.service.storage.blobs import make_blob_store
from curiosity.service.storage.db import Database


def parse_since(text: str | None) -> datetime | None:
    return datetime.fromisoformat(text.replace("Z", "+00:00")) if text else None


def run_export(
    settings: Settings,
    sel: Selection,
    fmt: str,
    out: str,
    *,
    shard_bytes: int,
    license: str,
    console: Console,
) -> dict:
    check_format(fmt)
    db, blobs = Database(settings), make_blob_store(settings)
    place = place_for(out, settings)
    try:
        with db.read() as session, Progress(console=console, transient=True) as progress:
            task = progress.add_task(f"exporting ({fmt})", total=total(session, sel))
            summary = export(
                session,
                blobs,
                sel,
                fmt,
                place,
                shard_bytes=shard_bytes,
                license=license,
                on_progress=lambda n: progress.update(task, completed=n),
            )
    finally:
        place.close()
        db.dispose()
    table = Table(
        title=f"exported {summary['records']} records to {summary['location']} ({fmt}, "
        f"{len(summary['files'])} files, {summary['bytes'] / 1e6:.1f} MB)"
    )
    for col in ("kind", "train", "validation", "eval"):
        table.add_column(col, justify="right")
    for kind, c in summary["counts"].items():
        table.add_row(kind, str(c["train"]), str(c["validation"]), str(c["eval"]))
    console.print(table)
    for s in summary["skipped"][:20]:
        console.print(f"left out {s['id']} ({s['kind']}): {s['reason']}", highlight=False)
    return summary


READERS = {
    "hf": (".parquet", lambda path, name: hf.read(path, name.split("/")[0])),
    "webdataset": (".tar", lambda path, name: wds.read(path)),
}


@dataclass
class ImportSummary:
    stored: dict[str, int] = field(default_factory=dict)  # per kind
    duplicate: dict[str, int] = field(default_factory=dict)
    bad: list[dict] = field(default_factory=list)  # {"file", "row", "id", "reason"}

    def count(self, what: dict, kind: str) -> None:
        what[kind] = what.get(kind, 0) + 1

    def to_dict(self, src: str) -> dict:
        return {
            "source": src,
            "stored": self.stored,
            "duplicate": self.duplicate,
            "bad": len(self.bad),
            "bad_rows": self.bad[:1000],
        }


def run_import(
    src: str,
    fmt: str,
    settings: Settings,
    *,
    server: str,
    key: str,
    grpc: str | None,
    console: Console,
) -> dict:
    from curiosity.robot.client import Client

    check_format(fmt)
    suffix, read = READERS[fmt]
    source = Source(src, settings)
    names = [n for n in source.names() if n.endswith(suffix)]
    summary = ImportSummary()
    with (
        Client(server, key, grpc_target=grpc, retry_for=120) as client,
        Progress(console=console, transient=True) as progress,
    ):
        task = progress.add_task(f"importing {len(names)} files", total=len(names))
        for name in names:
            with source.local(name) as path:
                _import_file(client, read(path, name), name, summary)
            progress.advance(task)
    table = Table(title=f"imported from {src} ({fmt}) into {server}")
    for col in ("kind", "stored", "already there"):
        table.add_column(col, justify="right")
    for kind in sorted(set(summary.stored) | set(summary.duplicate)):
        table.add_row(kind, str(summary.stored.get(kind, 0)), str(summary.duplicate.get(kind, 0)))
    console.print(table)
    for bad in summary.bad[:20]:
        where = (
            f"{bad['file']} row {bad['row']}"
            if bad["row"] is not None
            else f"{bad['file']} record {bad['id']}"
        )
        console.print(f"not imported: {where}: {bad['reason']}", highlight=False)
    return summary.to_dict(src)


def _import_file(client, rows, name: str, summary: ImportSummary) -> None:
    """Send one file's records, 32 at a time; each answer counted, each bad row named."""
    from curiosity.robot.records import Record, RecordError

    kinds: dict[str, str] = {}  # record id -> kind, for the answers

    def answered(ack) -> None:
        if not ack.delivered:  # invalid, or a conflict: another record under this id is stored
            summary.bad.append(
                {"file": name, "row": None, "id": ack.id, "reason": f"{ack.status}: {ack.reason}"}
            )
        else:
            summary.count(
                summary.stored if ack.status == "created" else summary.duplicate,
                kinds.get(ack.id, "?"),
            )

    for n, wire, images in rows:
        if isinstance(wire, Exception):
            summary.bad.append(
                {"file": name, "row": n, "id": None, "reason": f"not a record: {wire}"}
            )
            continue
        try:
            record = Record.from_json(wire, images)
            client.submit(record)
        except (RecordError, KeyError, TypeError, ValueError) as e:
            summary.bad.append({"file": name, "row": n, "id": wire.get("id"), "reason": str(e)})
            continue
        kinds[record.id] = record.kind
        if len(kinds) % 32 == 0:
            client.flush(on_ack=answered)
    client.flush(on_ack=answered)


def last_line(summary: dict) -> str:
    return json.dumps(summary, default=str)
