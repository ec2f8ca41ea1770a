"""The WebDataset layout: tar shards of a bounded size, one sample per record, that the
`webdataset` package's own loader reads.

    OUT/README.md                         the dataset card
    OUT/<kind>/<split>-<nnnnnn>.tar       grasp, push, poke, views x train, validation, eval

A sample is the files of one key, the record id: `<id>.json` (the record's wire JSON, with
`derived`, `split` and `images`, its image files in order) and one file per image,
`<id>.<role>.<png|jpg>` (views: `<id>.view_<nn>.<ext>`), the stored bytes. Tar members carry the
record's capture time and no owner, so a snapshot exports to the same bytes every time."""

import io
import json
import tarfile
from datetime import datetime
from pathlib import Path

from curiosity.service.exchange.records import Item
from curiosity.service.exchange.shards import ShardedWriter


def files_of(item: Item) -> list[tuple[str, bytes]]:
    """The sample's (member name, bytes), the JSON first."""
    names = [
        f"{im.role}.{im.extension}" if item.kind != "views" else f"view_{i:02d}.{im.extension}"
        for i, im in enumerate(item.images)
    ]
    doc = {
        **item.wire,
        "derived": item.derived,
        "split": item.split,
        "images": [
            {"role": im.role, "file": name, "sha256": im.sha256}
            for im, name in zip(item.images, names)
        ],
    }
    body = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return [(f"{item.id}.json", body)] + [
        (f"{item.id}.{name}", im.data) for im, name in zip(item.images, names)
    ]


class _Shard:
    def __init__(self, stage: Path, name: str):
        self.name = name
        self.tar = tarfile.open(stage / name, "w", format=tarfile.PAX_FORMAT)
        self.size = 0

    def add(self, item: Item) -> None:
        mtime = int(
            datetime.fromisoformat(item.wire["captured_at"].replace("Z", "+00:00")).timestamp()
        )
        for name, data in files_of(item):
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), mtime, 0o644
            self.tar.addfile(info, io.BytesIO(data))
            self.size += len(data) + 1024

    def close(self) -> None:
        self.tar.close()


class WdsWriter(ShardedWriter):
    format, suffix, digits = "webdataset", "tar", 6

    def new_file(self, stage: Path, name: str, kind: str) -> _Shard:
        return _Shard(stage, name)


def read(path: Path):
    """(sample number, wire JSON, [(role, bytes)]) of every sample in one shard, streamed: what the
    import sends. A sample that cannot be made a record yields the error in the wire's place."""
    n = 0
    with tarfile.open(path, "r|") as tar:  # a stream: one member at a time
        key, members = None, {}
        for info in tar:
            if not info.isfile():
                continue
            this = info.name.split(".", 1)[0]
            if key is not None and this != key:
                yield n, *_sample(members)
                n, members = n + 1, {}
            key = this
            file = tar.extractfile(info)
            assert file is not None  # a regular file (isfile above) always has its bytes
            members[info.name.split(".", 1)[1]] = file.read()
        if members:
            yield n, *_sample(members)


def _sample(members: dict[str, bytes]):
    try:
        doc = json.loads(members["json"])
        images = [(im["role"], members[im["file"]]) for im in doc.pop("images")]
        doc.pop("derived", None)
        doc.pop("split", None)
        return doc, images
    except (KeyError, TypeError, ValueError) as e:
        return e, []
