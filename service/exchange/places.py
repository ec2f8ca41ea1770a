"""Where an export's files go and an import's come from: a local folder, an S3 prefix
(s3://bucket/prefix, on the S3 endpoint the settings name), or the blob store (an export job's
result, downloaded from the API).

A file is written whole in a staging folder on local disk and then published: moved into the
folder, uploaded, or stored as a blob under its sha256. A reader never sees half a file, and memory
holds at most what a writer buffers (the staging folder takes the bytes)."""

import hashlib
import os
import shutil
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from curiosity.service.config import Settings
from curiosity.service.errors import InvalidInput
from curiosity.service.storage.blobs import BlobStore, sha256_hex


def _s3(settings: Settings):
    import boto3

    return boto3.client("s3", endpoint_url=settings.s3_endpoint_url, region_name=settings.s3_region)


def split_s3(url: str) -> tuple[str, str]:
    bucket, _, prefix = url.removeprefix("s3://").partition("/")
    if not bucket:
        raise InvalidInput(f"{url}: an S3 location is s3://bucket[/prefix]", field="out")
    return bucket, prefix.strip("/")


class Place(ABC):
    """A destination: `stage` is a local folder to write files in,
    `publish(name)` hands one over."""

    location: str

    def __init__(self, stage_in: Path | None = None):
        self.stage = Path(
            tempfile.mkdtemp(prefix=".partial-" if stage_in else "curiosity-export-", dir=stage_in)
        )
        self.files: list[dict] = []  # {"name", "size", "sha256"} in publishing order

    def publish(self, name: str) -> None:
        path = self.stage / name
        self.files.append({"name": name, "size": path.stat().st_size, "sha256": _file_sha256(path)})
        self._hand_over(name, path)

    @abstractmethod
    def _hand_over(self, name: str, path: Path) -> None:
        """Move, upload or store the finished file at `path` as `name`."""

    def close(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)


class FolderPlace(Place):
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.location = str(self.folder.resolve())
        super().__init__(stage_in=self.folder)  # the same disk: handing a file over is a rename

    def _hand_over(self, name: str, path: Path) -> None:
        target = self.folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)


class S3Place(Place):
    def __init__(self, url: str, settings: Settings):
        super().__init__()
        self.bucket, self.prefix = split_s3(url)
        self.client = _s3(settings)
        self.location = url

    def _hand_over(self, name: str, path: Path) -> None:
        key = f"{self.prefix}/{name}" if self.prefix else name
        self.client.upload_file(
            str(path), self.bucket, key
        )  # multipart from the file: memory stays flat
        path.unlink()


class BlobPlace(Place):
    """An export job's files, each a blob under its sha256 (the job's result lists them)."""

    def __init__(self, blobs: BlobStore):
        super().__init__()
        self.blobs = blobs
        self.location = "blob store"

    def _hand_over(self, name: str, path: Path) -> None:
        data = path.read_bytes()  # one file at a time: at most a shard
        self.blobs.put(sha256_hex(data), data)
        path.unlink()


def place_for(out: str, settings: Settings) -> Place:
    return S3Place(out, settings) if out.startswith("s3://") else FolderPlace(Path(out))


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Source:
    """Files to import: a local folder, or an S3 prefix (each file downloaded when it is read)."""

    def __init__(self, src: str, settings: Settings):
        self.src = src
        if src.startswith("s3://"):
            self.bucket, self.prefix = split_s3(src)
            self.client = _s3(settings)
        else:
            self.folder = Path(src)
            if not self.folder.is_dir():
                raise InvalidInput(f"{src}: no such folder", field="src")

    def names(self) -> list[str]:
        """Every file's name relative to the source, sorted."""
        if self.src.startswith("s3://"):
            pages = self.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=f"{self.prefix}/" if self.prefix else ""
            )
            keys = [o["Key"] for page in pages for o in page.get("Contents", [])]
            return sorted(k[len(self.prefix) + 1 :] if self.prefix else k for k in keys)
        return sorted(
            str(p.relative_to(self.folder))
            for p in self.folder.rglob("*")
            if p.is_file()
            and not any(part.startswith(".") for part in p.relative_to(self.folder).parts)
        )

    @contextmanager
    def local(self, name: str) -> Iterator[Path]:
        if not self.src.startswith("s3://"):
            yield self.folder / name
            return
        with tempfile.TemporaryDirectory(prefix="curiosity-import-") as tmp:
            path = Path(tmp) / Path(name).name
            self.client.download_file(
                self.bucket, f"{self.prefix}/{name}" if self.prefix else name, str(path)
            )
            yield path
