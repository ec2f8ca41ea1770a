"""One stored image that cannot be read back (its blob deleted, or overwritten with bytes that do
not decode) stops nothing: a promoted model still gets its index and answers /retrieve, the job
names each record it left out, and /metrics counts them. An index job that fails is said by
/readyz with its error, and retrieval answers from the last good index meanwhile, or says
precisely why it cannot.

A live `curiosity serve` without a worker; its jobs run in this process
(curiosity.workers.runner.run_job, as a worker would run them), on two tiny models made here, so
the test takes seconds."""

import time

import pytest

from curiosity.service.config import Settings
from curiosity.service.storage.blobs import LocalBlobStore, sha256_hex
from tests.service.serving.test_gallery import spoil
from tests.support import AUTH, NO_WORKER, Server, png, record, rest_post, store_tiny_model

FAST = NO_WORKER | {"CURIOSITY_MODEL_REFRESH_S": "0.3", "CURIOSITY_GALLERY_SETTLE_S": "0"}


@pytest.fixture
def run_here(tmp_path, monkeypatch):
    """Run a job of the server in `tmp_path` here, as its worker would."""
    from curiosity.service.config import get_settings
    from curiosity.workers import runner

    monkeypatch.setenv("CURIOSITY_DATA_DIR", str(tmp_path))
    for name, value in FAST.items():
        monkeypatch.setenv(name, value)
    get_settings.cache_clear()
    runner._parts.cache_clear()
    yield runner.run_job
    get_settings.cache_clear()
    runner._parts.cache_clear()


def retrieval_says(client, done, timeout: float = 30) -> str:
    """/readyz's retrieval check once `done(text)` holds."""
    deadline = time.monotonic() + timeout
    while True:
        text = client.get("/readyz").json()["checks"]["retrieval"]
        if done(text) or time.monotonic() > deadline:
            return text
        time.sleep(0.1)


def promote_and_index(client, run_job, model_id: str) -> str:
    index_job = client.post(f"/models/{model_id}/promote", headers=AUTH).json()["index_job_id"]
    assert run_job(index_job) in ("succeeded", "failed")
    return index_job


def test_a_served_model_with_unreadable_images_still_indexes_and_answers(
    tmp_path, run_here, monkeypatch
):
    srv = Server(tmp_path, FAST).start()
    try:
        with srv.client() as c:
            sent = []
            for k in range(8):
                rec, images = record(["grasp", "views", "push", "poke"][k % 4], seed=100 * k)
                assert rest_post(c, rec, images).status_code == 201
                sent.append((rec, [sha256_hex(data) for _, data in images]))
            a, b = (
                store_tiny_model(Settings(data_dir=tmp_path), 1),
                store_tiny_model(Settings(data_dir=tmp_path), 2),
            )
            (lost, lost_shas), (broken, broken_shas) = sent[0], sent[1]  # a grasp, a views record
            spoil(LocalBlobStore(tmp_path / "blobs"), lost_shas[0], "missing")
            spoil(LocalBlobStore(tmp_path / "blobs"), broken_shas[1], "corrupt")
            readable = sum(len(shas) for _, shas in sent[2:])

            # the first index job fails for another reason: nothing earlier to answer
            # from, and it says so
            from curiosity.service.serving import gallery

            with monkeypatch.context() as m:
                m.setattr(
                    gallery,
                    "build_index",
                    lambda *a, **k: (_ for _ in ()).throw(RuntimeError("out of memory")),
                )
                failed = promote_and_index(c, run_here, a)
            said = retrieval_says(c, lambda t: "failed" in t)
            assert said == (
                f"the index job {failed} of model {a} failed (RuntimeError: out of memory), and no "
                f"model promoted before it has an index to answer from: promote {a} again to "
                "build its own"
            )
            r = c.post(
                "/retrieve", files={"image": ("q.png", png(seed=5), "image/png")}, headers=AUTH
            )
            assert r.status_code == 503 and r.json()["detail"] == said

            # promoted again: indexed without the two records whose images cannot be read
            job = promote_and_index(c, run_here, a)
            assert c.get(f"/jobs/{job}", headers=AUTH).json()["status"] == "succeeded"
            assert retrieval_says(c, lambda t: t.startswith("ready")) == f"ready: {readable} images"
            events = c.get(f"/jobs/{job}/events", headers=AUTH, timeout=30).text
            assert "skipped 2 records whose images cannot be read" in events
            assert f"{lost['id']} (grasp: its image {lost_shas[0][:12]} " in events
            assert f"{broken['id']} (views: its image {broken_shas[1][:12]} " in events
            metrics = c.get("/metrics").text
            assert (
                'curiosity_unreadable_images_total{stage="index"} 4.0' in metrics
            )  # both of a's index jobs met them
            query = {"image": ("q.png", png(seed=300), "image/png")}  # the push's own image
            r = c.post("/retrieve?k=100", files=query, headers=AUTH).json()
            assert r["model_id"] == a and len(r["neighbors"]) == readable
            assert {n["interaction_id"] for n in r["neighbors"]} == {
                rec["id"] for rec, _ in sent[2:]
            }

            # the next model's index job fails: /readyz says so, and retrieval answers from a's
            with monkeypatch.context() as m:
                m.setattr(
                    gallery,
                    "build_index",
                    lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full")),
                )
                failed = promote_and_index(c, run_here, b)
            said = retrieval_says(c, lambda t: "failed" in t)
            assert said == (
                f"the index job {failed} of model {b} failed (RuntimeError: disk full); answering "
                f"from the index of model {a} ({readable} images), the last promoted before it, "
                f"until promoting {b} again builds its own"
            )
            r = c.post("/retrieve?k=3", files=query, headers=AUTH).json()
            assert (
                r["model_id"] == a
                and len(r["neighbors"]) == 3
                and r["neighbors"][0]["score"] > 0.999
            )
            assert (
                c.post("/embed", files=query, headers=AUTH).json()["model_id"] == b
            )  # b is what is served

            promote_and_index(c, run_here, b)
            assert retrieval_says(c, lambda t: t.startswith("ready")) == f"ready: {readable} images"
            assert c.post("/retrieve?k=3", files=query, headers=AUTH).json()["model_id"] == b

            # analysis leaves the same records out, and names them
            job = c.post(f"/models/{b}/analysis", headers=AUTH).json()["job_id"]
            assert run_here(job) == "succeeded"
            events = c.get(f"/jobs/{job}/events", headers=AUTH, timeout=30).text
            assert "records whose images cannot be read" in events and lost["id"] in events
            assert c.get(f"/models/{b}/analysis", headers=AUTH).json()["status"] == "ready"
            assert 'curiosity_unreadable_images_total{stage="analysis"}' in c.get("/metrics").text
    finally:
        srv.stop()
