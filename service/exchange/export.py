"""An export: the records a selection names, in a standard format, at a place, with a dataset
card; the same for `curiosity export` and an export job (workers/runner.py)."""

from collections import defaultdict
from collections.abc import Callable

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from curiosity.service.exchange import hf, wds
from curiosity.service.exchange.places import Place
from curiosity.service.exchange.records import (
    Fingerprint,
    Selection,
    check_snapshot,
    items,
    query_of,
)
from curiosity.service.interactions.splits import SPLITS
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import Job

FORMATS = {"hf": hf.HfWriter, "webdataset": wds.WdsWriter}
CARD = "README.md"


def check_format(fmt: str) -> None:
    from curiosity.service.errors import InvalidInput

    if fmt not in FORMATS:
        raise InvalidInput(
            f"format: unknown format {fmt!r} (one of {', '.join(FORMATS)})", field="format"
        )


def export(
    session: Session,
    blobs: BlobStore,
    sel: Selection,
    fmt: str,
    place: Place,
    *,
    shard_bytes: int,
    license: str = "other",
    on_progress: Callable[[int], None] | None = None,
) -> dict:
    """Write the selection at `place`; the summary: counts per kind and split, the files, the
    records left out for an unreadable image, the fingerprint of what was written."""
    check_format(fmt)
    check_snapshot(session, sel)
    writer = FORMATS[fmt](place, shard_bytes)
    counts: dict[str, dict[str, int]] = defaultdict(lambda: dict.fromkeys(SPLITS, 0))
    fingerprint = Fingerprint()
    skipped: list[dict] = []
    for kind in sel.kinds:
        for item in items(session, blobs, sel, kind, skipped):
            writer.add(item)
            fingerprint.add(item)
            counts[kind][item.split] += 1
            if on_progress and fingerprint.count % 100 == 0:
                on_progress(fingerprint.count)
        writer.end_kind(kind)
    writer.close()
    summary = {
        "format": fmt,
        "location": place.location,
        "selection": sel.to_dict(),
        "counts": {k: dict(v) for k, v in counts.items()},
        "records": fingerprint.count,
        "fingerprint": fingerprint.hexdigest(),
        "skipped": skipped,
    }
    (place.stage / CARD).write_text(
        card(session, summary, [f["name"] for f in place.files], license)
    )
    place.publish(CARD)
    summary["files"] = place.files
    summary["bytes"] = sum(f["size"] for f in place.files)
    return summary


def total(session: Session, sel: Selection) -> int:
    """How many records the selection names before the split and unreadable images are looked at
    (an upper bound, for progress)."""
    return sum(
        session.scalar(select(func.count()).select_from(query_of(sel, k).order_by(None).subquery()))
        for k in sel.kinds
    )


def card(session: Session, summary: dict, files: list[str], license: str) -> str:
    """The dataset card: YAML front matter (licence, and for `hf` the configs `datasets` reads),
    then what it holds and where it came from. Nothing in it depends on when it was written."""
    sel = summary["selection"]
    if sel["snapshot"]:
        job = session.get_one(Job, sel["snapshot"])
        source = (
            f"the dataset snapshot of training job `{job.id}` (fixed at "
            f"{job.snapshot.get('taken_at')}, "
            f"{sum(job.snapshot.get('counts', {}).values())} records)"
        )
    else:
        source = "every stored record not quarantined when the export began"
    front = [
        "---",
        f"license: {license}",
        "task_categories:",
        "- robotics",
        "tags:",
        "- curiosity",
        "- robot-interaction",
    ]
    if summary["format"] == "hf":
        front += hf.card_yaml(files)
    front.append("---")
    filters = (
        ", ".join(f"{k} = {v}" for k, v in sel.items() if v and k != "snapshot" and k != "kinds")
        or "none"
    )
    lines = [
        *front,
        "",
        "# Curiosity interaction dataset",
        "",
        "Interaction records of robots that grasp, push, poke and look at objects, as a Curiosity "
        "service stored them (the record format: docs/design.md of the Curiosity project, "
        '"Interaction records").',
        "",
        f"- Source: {source}.",
        f"- Kinds: {', '.join(sel['kinds'])}; other filters: {filters}.",
        f"- Records: {summary['records']}; fingerprint (sha256 over the records and their image "
        f"hashes, in this order): `{summary['fingerprint']}`.",
        f"- Left out (an image could not be read): {len(summary['skipped'])}.",
        f"- Licence: `{license}` (set by whoever exported it; `other` when none was given).",
        "",
        "## Counts",
        "",
        "| kind | train | validation | eval |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {kind} | {c['train']} | {c['validation']} | {c['eval']} |"
        for kind, c in summary["counts"].items()
    ]
    lines += [
        "",
        'Splits: `eval` are the held-out objects (a robot marks them, meta.split = "eval"; never '
        "training data); `validation` one training object in ten by a hash of its id; "
        "`train` the rest.",
        "",
        "## Layout",
        "",
    ]
    if summary["format"] == "hf":
        lines += [
            "`<kind>/<split>-<nnnnn>.parquet`. Load a kind with "
            '`datasets.load_dataset("<this folder>", "grasp")` or '
            '`datasets.load_dataset("parquet", data_dir="<this folder>/grasp")`.',
            "",
            "| kind | columns |",
            "|---|---|",
        ]
        lines += [
            f"| {kind} | "
            f"{', '.join(f'`{n}` ({_type(t)})' for n, t in hf.COMMON + hf.COLUMNS[kind])} |"
            for kind in summary["counts"]
        ]
    else:
        lines += [
            "`<kind>/<split>-<nnnnnn>.tar`, one sample per record: `<id>.json` (the record, with "
            "`derived`, `split` and `images`, the sample's image files in order) and "
            "`<id>.<role>.<png|jpg>` (views: `<id>.view_<nn>.<ext>`). Read with "
            "`webdataset.WebDataset(urls)`."
        ]
    return "\n".join(lines) + "\n"


def _type(t) -> str:
    return (
        "Image"
        if t == hf.IMAGE
        else "list of Image"
        if str(t).startswith("list<element: struct")
        else str(t)
    )
