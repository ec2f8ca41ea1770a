"""What both layouts share: items of one kind at a time, in order, into a file per (kind, split),
`<kind>/<split>-<n>.<suffix>`, that ends once it passes the shard size; each file handed to the
place as it ends, so a writer holds one open file per split of the kind being written."""

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Protocol

from curiosity.service.exchange.places import Place
from curiosity.service.exchange.records import Item


class File(Protocol):
    name: str

    @property
    def size(self) -> int: ...

    def add(self, item: Item) -> None: ...

    def close(self) -> None: ...


class ShardedWriter(ABC):
    format: str
    suffix: str
    digits: int

    def __init__(self, place: Place, shard_bytes: int):
        self.place, self.shard_bytes = place, shard_bytes
        self.open: dict[tuple[str, str], File] = {}
        self.numbers: dict[tuple[str, str], int] = {}

    @abstractmethod
    def new_file(self, stage: Path, name: str, kind: str) -> File:
        """An open file of the layout at stage/name, for records of `kind`."""

    def add(self, item: Item) -> None:
        key = (item.kind, item.split)
        f = self.open.get(key)
        if f is None:
            n = self.numbers.get(key, 0)
            self.numbers[key] = n + 1
            name = f"{item.kind}/{item.split}-{n:0{self.digits}d}.{self.suffix}"
            (self.place.stage / name).parent.mkdir(parents=True, exist_ok=True)
            f = self.open[key] = self.new_file(self.place.stage, name, item.kind)
        f.add(item)
        if f.size >= self.shard_bytes:
            self._end(key)

    def _end(self, key: tuple[str, str]) -> None:
        f = self.open.pop(key)
        f.close()
        self.place.publish(f.name)

    def end_kind(self, kind: str) -> None:
        for key in sorted(k for k in self.open if k[0] == kind):
            self._end(key)

    def close(self) -> None:
        for key in sorted(self.open):
            self._end(key)
