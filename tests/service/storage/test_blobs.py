"""The blob store's contract, on a directory and on a real S3-compatible server."""

import pytest

from service.storage.blobs import LocalBlobStore, S3BlobStore, sha256_hex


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
