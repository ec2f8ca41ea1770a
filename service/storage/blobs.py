"""The blob store: create-once writes of bytes under their sha256, on a directory or on S3."""

import ctypes
import hashlib
import os
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Protocol
from urllib.parse import urlparse

from service.config import Settings


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class BlobStore(Protocol):
    def put(self, key: str, data: bytes) -> bool:
        """Store `data` under `key` unless it is there already; True if this call wrote it."""

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        """put() each item; all are durable when it returns. The keys this call wrote."""

    def get(self, key: str) -> bytes:
        """The bytes under `key`; KeyError if none."""

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None: ...

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        """Every key, or those last written more than `older_than_s` seconds ago."""

    def ping(self) -> None:
        """Raise if the store cannot be reached."""


def _syncfs(path: Path) -> bool:
    """Flush the filesystem that holds `path` in one call (Linux); False where there is none."""
    libc = ctypes.CDLL(None, use_errno=True)
    if not hasattr(libc, "syncfs"):
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        if libc.syncfs(fd) != 0:
            raise OSError(ctypes.get_errno(), "syncfs failed")
    finally:
        os.close(fd)
    return True


class LocalBlobStore:
    """A directory: `ab/cd/abcd...`. A write goes to a temporary file, then is linked into place,
    so a reader never sees a partial blob and a second writer of the same key does nothing.
    A batch is made durable by one filesystem flush (syncfs), not one fsync per file and folder:
    measured here, 64 blobs of 100 KB take ~10 ms instead of ~230 ms."""

    def __init__(self, root: Path, fsync: bool = True):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.tmp = self.root / ".tmp"
        self.tmp.mkdir(exist_ok=True)
        self.fsync = fsync
        self._folders: set[Path] = set()  # made already (never removed): no mkdir a write

    def _path(self, key: str) -> Path:
        if len(key) < 8 or not all(c in "0123456789abcdef" for c in key):
            raise KeyError(key)  # keys are our hashes, never client paths
        return self.root / key[:2] / key[2:4] / key

    def _write(self, key: str, data: bytes) -> Path | None:
        path = self._path(key)
        if path.exists():
            return None
        if path.parent not in self._folders:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._folders.add(path.parent)
        fd, tmp = tempfile.mkstemp(dir=self.tmp)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            try:
                os.link(tmp, path)
            except FileExistsError:
                return None
            return path
        finally:
            os.unlink(tmp)

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        written = {key: path for key, data in items.items() if (path := self._write(key, data)) is not None}
        if written and self.fsync and not _syncfs(self.root):
            for path in written.values():
                for target in (path, path.parent):
                    fd = os.open(target, os.O_RDONLY)
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)
        return set(written)

    def put(self, key: str, data: bytes) -> bool:
        return bool(self.put_many({key: data}))

    def get(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError:
            raise KeyError(key) from None

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        cutoff = time.time() - older_than_s
        for path in self.root.glob("??/??/*"):
            if path.stat().st_mtime <= cutoff:
                yield path.name

    def ping(self) -> None:
        if not os.access(self.root, os.W_OK):
            raise OSError(f"blob directory {self.root} is not writable")


class S3BlobStore:
    """An S3-compatible bucket (S3, MinIO, SeaweedFS). Create-once by a conditional put."""

    def __init__(self, bucket: str, prefix: str = "", endpoint_url: str | None = None, region: str = "us-east-1"):
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        self.client = boto3.client(
            "s3",
            endpoint_url=endpoint_url,
            region_name=region,
            # an endpoint that does not answer at all fails a call in a minute or so, not in five
            config=Config(retries={"max_attempts": 5, "mode": "standard"}, max_pool_connections=32,
                          connect_timeout=5, read_timeout=30),
        )
        # readiness asks once and soon: the retries above would make a probe of a store that is
        # down take as long as a write's whole backoff (~15 s)
        self._probe = boto3.client("s3", endpoint_url=endpoint_url, region_name=region, config=Config(
            retries={"max_attempts": 1, "mode": "standard"}, connect_timeout=2, read_timeout=5))

    def _key(self, key: str) -> str:
        return self.prefix + key

    def put(self, key: str, data: bytes) -> bool:
        from botocore.exceptions import ClientError

        if self.exists(key):
            return False
        try:
            self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data, IfNoneMatch="*")
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("PreconditionFailed", "ConditionalRequestConflict"):
                return False
            raise
        return True

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        # S3 puts are bound by round trips, not bandwidth: send them side by side
        keys = list(items)
        with ThreadPoolExecutor(min(16, max(1, len(keys)))) as pool:
            wrote = list(pool.map(lambda k: self.put(k, items[k]), keys))
        return {k for k, w in zip(keys, wrote) if w}

    def get(self, key: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                raise KeyError(key) from None
            raise

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self._key(key))
            return True
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return False
            raise

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        cutoff = time.time() - older_than_s
        pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=self.prefix)
        for page in pages:
            for obj in page.get("Contents", []):
                if obj["LastModified"].timestamp() <= cutoff:
                    yield obj["Key"][len(self.prefix) :]

    def ping(self) -> None:
        self._probe.head_bucket(Bucket=self.bucket)


def make_blob_store(settings: Settings) -> BlobStore:
    url = urlparse(settings.resolved_blob_url())
    if url.scheme == "file":
        return LocalBlobStore(Path(url.path), fsync=settings.blob_fsync)
    if url.scheme == "s3":
        return S3BlobStore(url.netloc, url.path, endpoint_url=settings.s3_endpoint_url, region=settings.s3_region)
    raise ValueError(f"blob_url: unsupported scheme {url.scheme!r} (use file:// or s3://)")
