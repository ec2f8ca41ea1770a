"""The blob store: bytes under their sha256, on a directory or on S3.

A blob is what its name says. Every read is checked against its key (`get`; measured here, the
sha256 of a 90 KB PNG takes ~0.11 ms, its decode ~0.5 ms, so every read pays it rather than a
schedule), and a blob whose bytes do not match is never handed out: it raises `CorruptBlob`, is
logged and counted, and `corrupt_seen()` lists it for /readyz. A write of a blob that is there
already compares what is there with what it would write, and replaces it when they differ, so the
right bytes sent again repair a corrupt blob (and re-create a missing one)."""

import ctypes
import hashlib
import logging
import os
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Protocol
from urllib.parse import urlparse

from curiosity.service import metrics
from curiosity.service.config import Settings

log = logging.getLogger("curiosity.blobs")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class MissingBlob(KeyError):
    """No blob under the key."""

    def __init__(self, key: str):
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:
        return f"blob {self.key} is missing"


class CorruptBlob(KeyError):
    """The bytes under the key do not hash to it. A KeyError: to a reader it is as gone as a
    missing blob."""

    def __init__(self, key: str):
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:
        return f"blob {self.key} is corrupt (its bytes do not hash to its key)"


_seen_lock = threading.Lock()
_corrupt_seen: dict[
    str, None
] = {}  # corrupt blobs this process read, in order, until read intact again


def corrupt_seen() -> list[str]:
    """The corrupt blobs this process has read and not since read intact or rewritten."""
    with _seen_lock:
        return list(_corrupt_seen)


def _intact_again(key: str) -> None:
    if key in _corrupt_seen:
        with _seen_lock:
            _corrupt_seen.pop(key, None)


def verified(key: str, data: bytes) -> bytes:
    """`data` if it hashes to `key`; else CorruptBlob, logged, counted and remembered."""
    if sha256_hex(data) == key:
        _intact_again(key)
        return data
    log.error(
        "blob %s is corrupt: its %d bytes hash to %s; not served", key, len(data), sha256_hex(data)
    )
    metrics.CORRUPT_BLOBS.inc()
    with _seen_lock:
        _corrupt_seen[key] = None
    raise CorruptBlob(key)


class BlobStore(Protocol):
    def put(self, key: str, data: bytes) -> bool:
        """Store `data` under `key` unless exactly those bytes are there; True if this call wrote
        them (a new blob, or the right bytes over other ones)."""

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        """put() each item; all are durable when it returns. The keys this call wrote."""

    def read(self, key: str) -> bytes:
        """The bytes under `key`, unchecked; MissingBlob if none."""

    def get(self, key: str) -> bytes:
        """The bytes under `key`, checked against it; MissingBlob if none, CorruptBlob if they
        do not hash to it."""

    def exists(self, key: str) -> bool: ...

    def missing(self, keys: Iterable[str]) -> set[str]:
        """Those of `keys` that are not stored."""

    def delete(self, key: str) -> None: ...

    def delete_many(self, keys: list[str]) -> None: ...

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        """Every key, or those last written more than `older_than_s` seconds ago."""

    def remove_unfinished(self, older_than_s: float) -> int:
        """Remove what writes cut short left (a killed process's temporary files) more than
        `older_than_s` seconds ago; how many. None of it is a blob: nothing is under a key."""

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
    so a reader never sees a partial blob and a second writer of the same bytes does nothing;
    other bytes in place (a corrupt file) are replaced by a rename, as atomic for a reader.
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

    @staticmethod
    def _holds(path: Path, data: bytes) -> bool | None:
        """Whether the file holds exactly `data`; None if there is no file."""
        try:
            if path.stat().st_size != len(data):
                return False
            return path.read_bytes() == data
        except FileNotFoundError:
            return None

    def _write(self, key: str, data: bytes) -> Path | None:
        path = self._path(key)
        held = self._holds(path, data)
        if held:
            return None
        if path.parent not in self._folders:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._folders.add(path.parent)
        fd, tmp = tempfile.mkstemp(dir=self.tmp)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            if held is None:
                try:
                    os.link(tmp, path)
                    return path
                except FileExistsError:  # another writer, just now
                    if self._holds(path, data):
                        return None
            os.replace(tmp, path)
            log.warning("blob %s held other bytes: rewritten with the right ones", key)
            _intact_again(key)
            return path
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        written = {
            key: path for key, data in items.items() if (path := self._write(key, data)) is not None
        }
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

    def read(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError:
            raise MissingBlob(key) from None

    def get(self, key: str) -> bytes:
        return verified(key, self.read(key))

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def missing(self, keys: Iterable[str]) -> set[str]:
        return {key for key in keys if not self._path(key).exists()}

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def delete_many(self, keys: list[str]) -> None:
        for key in keys:
            self.delete(key)

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        cutoff = time.time() - older_than_s
        for path in self.root.glob("??/??/*"):
            try:
                if path.stat().st_mtime <= cutoff:
                    yield path.name
            except FileNotFoundError:  # removed since the listing
                continue

    def remove_unfinished(self, older_than_s: float) -> int:
        cutoff, removed = time.time() - older_than_s, 0
        for path in self.tmp.iterdir():
            try:
                if path.stat().st_mtime <= cutoff:
                    path.unlink()
                    removed += 1
            except FileNotFoundError:  # its writer linked or removed it just now
                continue
        return removed

    def ping(self) -> None:
        if not os.access(self.root, os.W_OK):
            raise OSError(f"blob directory {self.root} is not writable")


class S3BlobStore:
    """An S3-compatible bucket (S3, MinIO, SeaweedFS). Create-once by a conditional put; an object
    already there is compared by its ETag (the MD5 of a single-part upload; the bytes are fetched
    only when it is not one) and put again, unconditionally, when it holds other bytes."""

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        endpoint_url: str | None = None,
        region: str = "us-east-1",
    ):
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        self.client = boto3.client(
            "s3",
            endpoint_url=endpoint_url,
            region_name=region,
            # an endpoint that does not answer at all fails a call in a minute or so, not in five
            config=Config(
                retries={"max_attempts": 5, "mode": "standard"},
                max_pool_connections=32,
                connect_timeout=5,
                read_timeout=30,
            ),
        )
        # readiness asks once and soon: the retries above would make a probe of a store that is
        # down take as long as a write's whole backoff (~15 s)
        self._probe = boto3.client(
            "s3",
            endpoint_url=endpoint_url,
            region_name=region,
            config=Config(
                retries={"max_attempts": 1, "mode": "standard"}, connect_timeout=2, read_timeout=5
            ),
        )

    def _key(self, key: str) -> str:
        return self.prefix + key

    def _head(self, key: str) -> dict | None:
        from botocore.exceptions import ClientError

        try:
            return self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return None
            raise

    def _holds(self, key: str, head: dict, data: bytes) -> bool:
        if head.get("ContentLength") != len(data):
            return False
        if head.get("ETag", "").strip('"') == hashlib.md5(data, usedforsecurity=False).hexdigest():
            return True
        try:  # an ETag that is no MD5 (SSE-KMS, a multipart upload) says nothing: compare the bytes
            return self.read(key) == data
        except MissingBlob:
            return False

    def put(self, key: str, data: bytes) -> bool:
        from botocore.exceptions import ClientError

        head = self._head(key)
        if head is None:
            try:
                self.client.put_object(
                    Bucket=self.bucket, Key=self._key(key), Body=data, IfNoneMatch="*"
                )
                return True
            except ClientError as e:
                if e.response.get("Error", {}).get("Code") not in (
                    "PreconditionFailed",
                    "ConditionalRequestConflict",
                ):
                    raise
            head = self._head(key)  # another writer, just now
        if head is not None and self._holds(key, head, data):
            return False
        self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data)
        if head is not None:
            log.warning("blob %s held other bytes: rewritten with the right ones", key)
        _intact_again(key)
        return True

    def put_many(self, items: dict[str, bytes]) -> set[str]:
        # S3 puts are bound by round trips, not bandwidth: send them side by side
        keys = list(items)
        with ThreadPoolExecutor(min(16, max(1, len(keys)))) as pool:
            wrote = list(pool.map(lambda k: self.put(k, items[k]), keys))
        return {k for k, w in zip(keys, wrote) if w}

    def read(self, key: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                raise MissingBlob(key) from None
            raise

    def get(self, key: str) -> bytes:
        return verified(key, self.read(key))

    def exists(self, key: str) -> bool:
        return self._head(key) is not None

    def missing(self, keys: Iterable[str]) -> set[str]:
        keys = list(keys)
        if not keys:
            return set()
        with ThreadPoolExecutor(min(16, len(keys))) as pool:
            return {k for k, there in zip(keys, pool.map(self.exists, keys)) if not there}

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def delete_many(self, keys: list[str]) -> None:
        for start in range(0, len(keys), 1000):  # one request a thousand keys
            objects = [{"Key": self._key(k)} for k in keys[start : start + 1000]]
            answer = self.client.delete_objects(
                Bucket=self.bucket, Delete={"Objects": objects, "Quiet": True}
            )
            if answer.get("Errors"):
                raise OSError(
                    f"S3 did not delete {len(answer['Errors'])} blob(s): {answer['Errors'][0]}"
                )

    def keys(self, older_than_s: float = 0.0) -> Iterator[str]:
        cutoff = time.time() - older_than_s
        pages = self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=self.prefix
        )
        for page in pages:
            for obj in page.get("Contents", []):
                if obj["LastModified"].timestamp() <= cutoff:
                    yield obj["Key"][len(self.prefix) :]

    def remove_unfinished(self, older_than_s: float) -> int:
        return 0  # a PUT is stored whole or not at all

    def ping(self) -> None:
        self._probe.head_bucket(Bucket=self.bucket)


def make_blob_store(settings: Settings) -> BlobStore:
    url = urlparse(settings.resolved_blob_url())
    if url.scheme == "file":
        return LocalBlobStore(Path(url.path), fsync=settings.blob_fsync)
    if url.scheme == "s3":
        return S3BlobStore(
            url.netloc, url.path, endpoint_url=settings.s3_endpoint_url, region=settings.s3_region
        )
    raise ValueError(f"blob_url: unsupported scheme {url.scheme!r} (use file:// or s3://)")
