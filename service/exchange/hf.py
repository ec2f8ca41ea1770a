"""The Hugging Face dataset layout: parquet files a `datasets` user loads with no code of ours.

    OUT/README.md                           the dataset card: one config per kind, its splits
    OUT/<kind>/<split>-<nnnnn>.parquet      grasp, push, poke, views x train, validation, eval

`datasets.load_dataset(OUT, "grasp")` reads a kind with its splits from the card;
`datasets.load_dataset("parquet", data_dir=OUT/"grasp")` reads the same files. Each file's schema
carries `datasets`' own feature metadata (the "huggingface" key), so images come back as the
`Image` feature (the stored bytes, PNG or JPEG as the robot sent them, no path) and views as a
list of images. Columns: the record's wire fields (id, robot_id, object_id, captured_at, the
kind's body), what the server derived (grasp angle_bin, poke_slope / poke_intercept), split,
category and material (from meta, null where absent) and meta itself as JSON text.

A file ends when it passes the shard size; a row group when its buffer passes ROW_GROUP_BYTES, so
a writer holds at most one row group per open file (one kind's three splits at a time)."""

import json
from datetime import datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from curiosity.service.exchange.records import BODY, DERIVED, Item
from curiosity.service.exchange.shards import ShardedWriter

ROW_GROUP_BYTES = 8 << 20
IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
F64, STR = pa.float64(), pa.string()

COMMON = [
    ("id", STR),
    ("robot_id", STR),
    ("object_id", STR),
    ("captured_at", pa.timestamp("us", tz="UTC")),
    ("split", STR),
    ("category", STR),
    ("material", STR),
    ("meta", STR),
]
COLUMNS = {
    "grasp": [
        ("image", IMAGE),
        ("u", F64),
        ("v", F64),
        ("theta_deg", F64),
        ("success", pa.bool_()),
        ("angle_bin", pa.int32()),
    ],
    "push": [
        ("image_before", IMAGE),
        ("image_after", IMAGE),
        ("x_start", F64),
        ("y_start", F64),
        ("x_final", F64),
        ("y_final", F64),
        ("z_height", F64),
    ],
    "poke": [
        ("image", IMAGE),
        ("poke_series", pa.list_(pa.list_(F64))),
        ("poke_slope", F64),
        ("poke_intercept", F64),
    ],
    "views": [("views", pa.list_(IMAGE))],
}
IMAGE_COLUMNS = {
    "grasp": {"image": "image"},
    "poke": {"image": "image"},
    "push": {"image_before": "image_before", "image_after": "image_after"},
}


def _feature(t: pa.DataType) -> dict:
    """`datasets`' feature of an arrow type (its JSON form, as `datasets` writes it)."""
    if t == IMAGE:
        return {"_type": "Image"}
    if pa.types.is_list(t):
        return {"feature": _feature(t.value_type), "_type": "List"}
    names = {
        pa.float64(): "float64",
        pa.string(): "string",
        pa.bool_(): "bool",
        pa.int32(): "int32",
    }
    dtype = names.get(t) or f"timestamp[{t.unit}, tz={t.tz}]"
    return {"dtype": dtype, "_type": "Value"}


def schema(kind: str) -> pa.Schema:
    fields = COMMON + COLUMNS[kind]
    features = {name: _feature(t) for name, t in fields}
    return pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": features}})})


def row(item: Item) -> dict:
    w, meta = item.wire, item.wire["meta"]
    out = {
        "id": w["id"],
        "robot_id": w["robot_id"],
        "object_id": w["object_id"],
        "captured_at": datetime.fromisoformat(w["captured_at"].replace("Z", "+00:00")),
        "split": item.split,
        "category": _text(meta.get("category")),
        "material": _text(meta.get("material")),
        "meta": json.dumps(meta, sort_keys=True, separators=(",", ":")),
    }
    if item.kind == "views":
        out["views"] = [{"bytes": im.data, "path": None} for im in item.images]
    else:
        by_role = {im.role: im for im in item.images}
        for column, role in IMAGE_COLUMNS[item.kind].items():
            out[column] = {"bytes": by_role[role].data, "path": None}
    body = w.get(item.kind) or {}
    if item.kind == "poke":
        out["poke_series"] = body["series"]
    else:
        out.update({f: body[f] for f in BODY[item.kind]})
    out.update({f: item.derived[f] for f in DERIVED[item.kind]})
    return out


def _text(value) -> str | None:
    return value if isinstance(value, str) else None


class _File:
    def __init__(self, stage: Path, name: str, kind: str):
        self.name, self.kind = name, kind
        # no statistics: images' min/max would double what a row group writes, and
        # nothing filters on them
        self.writer = pq.ParquetWriter(
            stage / name, schema(kind), compression="zstd", write_statistics=False
        )
        self.rows: list[dict] = []
        self.buffered = self.written = 0

    @property
    def size(self) -> int:
        return self.written + self.buffered

    def add(self, item: Item) -> None:
        self.rows.append(row(item))
        self.buffered += item.size
        if self.buffered >= ROW_GROUP_BYTES:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.writer.write_table(pa.Table.from_pylist(self.rows, schema=schema(self.kind)))
            self.written += self.buffered
            self.rows, self.buffered = [], 0

    def close(self) -> None:
        self.flush()
        self.writer.close()


class HfWriter(ShardedWriter):
    format, suffix, digits = "hf", "parquet", 5

    def new_file(self, stage: Path, name: str, kind: str) -> _File:
        return _File(stage, name, kind)


def card_yaml(files: list[str]) -> list[str]:
    """The card's `configs`: one per kind, each split its files (datasets reads it)."""
    lines = ["configs:"]
    by_kind: dict[str, list[str]] = {}
    for name in files:
        if name.endswith(".parquet"):
            kind, base = name.split("/", 1)
            splits = by_kind.setdefault(kind, [])
            if base.split("-")[0] not in splits:
                splits.append(base.split("-")[0])
    for kind, splits in by_kind.items():
        lines += [f"- config_name: {kind}", "  data_files:"]
        for split in splits:
            lines += [f"  - split: {split}", f"    path: {kind}/{split}-*.parquet"]
    return lines


def read(path: Path, kind: str, batch_rows: int = 64):
    """(row number, wire JSON, [(role, bytes)]) of every record in one parquet file of `kind`, a
    batch at a time: what the import sends. A row that cannot be made a record yields the error
    in the wire's place."""
    f = pq.ParquetFile(path)
    n = 0
    for batch in f.iter_batches(batch_size=batch_rows):
        for r in batch.to_pylist():
            try:
                yield n, *wire_of_row(kind, r)
            except (KeyError, TypeError, ValueError) as e:
                yield n, e, []
            n += 1


def wire_of_row(kind: str, r: dict) -> tuple[dict, list[tuple[str, bytes]]]:
    captured = r["captured_at"]
    wire = {
        "id": r["id"],
        "kind": kind,
        "robot_id": r["robot_id"],
        "object_id": r["object_id"],
        "captured_at": captured.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        if not isinstance(captured, str)
        else captured,
        "meta": json.loads(r["meta"]) if r.get("meta") else {},
    }
    if kind == "views":
        return wire, [("view", v["bytes"]) for v in r["views"]]
    if kind == "poke":
        wire["poke"] = {"series": r["poke_series"]}
    else:
        wire[kind] = {f: r[f] for f in BODY[kind]}
    return wire, [(role, r[column]["bytes"]) for column, role in IMAGE_COLUMNS[kind].items()]
