"""Reading a stored image back, for every consumer of stored images (the gallery and the index job,
training, evaluation, analysis, exports).

An image was checked whole when its record was accepted, but its blob can still go missing (a file
deleted by hand, a lost disk) or stop decoding (bytes overwritten, a decoder that refuses what an
older one took). One such image must never stop a job or the gallery: each consumer leaves its
record out, names it (`skip_note`) and counts it, and goes on. Only these two are unreadable; a
blob store that does not answer is a storage fault, which fails the work to be tried again."""

import numpy as np

from curiosity.service.errors import InvalidInput
from curiosity.service.interactions.images import decode
from curiosity.service.storage.blobs import BlobStore


class Unreadable(Exception):
    """A stored image that cannot be read back; the message says which and why."""

    def __init__(self, sha256: str, why: str):
        super().__init__(f"its image {sha256[:12]} {why}")
        self.sha256 = sha256


def read_bytes(blobs: BlobStore, sha256: str) -> bytes:
    """The stored image's bytes, checked against their hash; Unreadable when its blob is missing
    or holds other bytes."""
    try:
        return blobs.get(sha256)
    except KeyError as e:  # missing, or (a store that checks what it reads) not the blob's bytes
        raise Unreadable(sha256, f"cannot be read from the blob store ({_said(e)})") from None


def read_image(blobs: BlobStore, sha256: str) -> np.ndarray:
    """The stored image, decoded (RGB uint8 HxWx3); Unreadable when its blob is missing or its
    bytes do not decode."""
    data = read_bytes(blobs, sha256)
    try:
        return decode(data, stored=True)
    except InvalidInput:
        raise Unreadable(sha256, "does not decode") from None


def _said(e: KeyError) -> str:
    """What the store said of the blob: its error's own words where it has them, else "missing"."""
    return str(e) if type(e).__str__ is not KeyError.__str__ else "missing"


def skip_note(record_id: str, kind: str, error: Unreadable) -> dict:
    """What a consumer says of a record it left out for an unreadable image (the form training's
    skipped records take: workers/data/usable.py)."""
    return {"id": record_id, "kind": kind, "reason": str(error), "image": error.sha256}
