"""The blob store's contract, on a directory and on a real S3-compatible server."""

import pytest

from curiosity.service.storage.blobs import (
    CorruptBlob,
    LocalBlobStore,
    MissingBlob,
    S3BlobStore,
    corrupt_seen,
    sha256_hex,
)


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return LocalBlobStore(tmp_path / "blobs")
    bucket = request.getfixturevalue("s3_bucket")
    return S3BlobStore(bucket, "prefix", endpoint_url=request.getfixturevalue("s3_endpoint"))


def test_create_once(store):
    data = b"\x89PNG some bytes"
    key = sha256_hex(data)
    assert not store.exists(key)
    assert store.put(key, data) is True
    assert store.put(key, data) is False  # a second writer of the same content does nothing
    assert store.get(key) == data and store.exists(key)
    assert list(store.keys()) == [key]
    assert list(store.keys(older_than_s=3600)) == []
    store.delete(key)
    with pytest.raises(KeyError):
        store.get(key)
    store.ping()


def test_local_keys_are_hashes_not_paths(tmp_path):
    store = LocalBlobStore(tmp_path / "blobs")
    with pytest.raises(KeyError):
        store.put("../../etc/passwd", b"x")


def overwrite(store, key: str, data: bytes) -> None:
    """Other bytes under `key`, behind the store's back."""
    if isinstance(store, LocalBlobStore):
        store._path(key).write_bytes(data)
    else:
        store.client.put_object(Bucket=store.bucket, Key=store._key(key), Body=data)


def test_a_read_is_checked_against_the_key_and_the_right_bytes_repair_it(store):
    data = b"\x89PNG the right bytes"
    key = sha256_hex(data)
    store.put(key, data)
    for wrong in (b"\x89PNG the wrong bytes", data[:-1]):  # as long, and shorter
        overwrite(store, key, wrong)
        with pytest.raises(CorruptBlob):
            store.get(key)  # never handed out
        assert key in corrupt_seen() and store.read(key) == wrong  # read() is the unchecked bytes
        assert store.put(key, data) is True  # the same bytes sent again are written over them
        assert store.get(key) == data and key not in corrupt_seen()
        assert store.put(key, data) is False
    other = sha256_hex(b"never stored")
    assert store.missing([key, other]) == {other}
    store.delete_many([key])
    assert store.missing([key, other]) == {key, other}
    with pytest.raises(MissingBlob):
        store.get(key)
    assert (
        store.put(key, data) is True and store.get(key) == data
    )  # and a missing one is written again


def test_an_s3_etag_that_is_no_md5_is_checked_by_the_bytes(s3_bucket, s3_endpoint):
    store = S3BlobStore(s3_bucket, "etags", endpoint_url=s3_endpoint)
    data = b"\x89PNG some bytes"
    key = sha256_hex(data)
    store.put(key, data)
    multipart = {"ContentLength": len(data), "ETag": '"0123456789abcdef0123456789abcdef-2"'}
    assert store._holds(key, multipart, data) and not store._holds(key, multipart, data[::-1])
