"""The gallery's index: exact when small, IVF past the threshold with nprobe tuned for a recall; and
what API processes add to it after it was built, persisted so that every process holds the same."""

import json
import uuid

import faiss
import numpy as np
import pytest

from curiosity.service.serving.gallery import Gallery, build_index, l2_normalize, tune_nprobe


def clustered(n: int, dim: int, clusters: int, spread: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = np.random.default_rng(99).standard_normal((clusters, dim)).astype(np.float32)
    return l2_normalize(
        centres[rng.integers(0, clusters, n)]
        + spread * rng.standard_normal((n, dim)).astype(np.float32)
    )


def recall(index, queries, base, k=10) -> float:
    exact = faiss.knn(queries, base, k, metric=faiss.METRIC_INNER_PRODUCT)[1]
    found = index.search(queries, k)[1]
    return float(np.mean([len(set(f) & set(e)) / k for f, e in zip(found, exact)]))


def test_small_galleries_are_exact():
    x = clustered(500, 16, 10, 0.5, 0)
    index = build_index(x, ann_threshold=1000)
    assert isinstance(index, faiss.IndexFlatIP) and index.ntotal == 500


def test_tuned_nprobe_reaches_the_recall_on_fresh_queries():
    x = clustered(20_000, 32, 200, 0.6, 1)
    index = build_index(x, ann_threshold=10_000, recall=0.95)
    assert isinstance(index, faiss.IndexIVFFlat) and index.nlist == int(4 * np.sqrt(20_000))
    assert 1 <= index.nprobe < index.nlist  # approximate: it searches a few lists, not all
    queries = clustered(300, 32, 200, 0.6, 2)  # not in the gallery
    assert recall(index, queries, x) >= 0.93  # the target, up to sampling error


def test_harder_data_gets_more_lists():
    """Vectors spread more thinly over their clusters need more lists searched for one recall."""
    easy, hard = clustered(20_000, 32, 200, 0.3, 3), clustered(20_000, 32, 20, 1.5, 4)
    nprobes = {}
    for name, x in (("easy", easy), ("hard", hard)):
        index = build_index(x, ann_threshold=10_000, nprobe=1)
        nprobes[name], reached = tune_nprobe(index, x, 0.95)
        assert reached >= 0.95
    assert nprobes["hard"] > nprobes["easy"]


def test_the_tuned_nprobe_persists(tmp_path):
    from curiosity.service.storage.blobs import LocalBlobStore

    x = clustered(12_000, 16, 100, 0.5, 5)
    index = build_index(x, ann_threshold=10_000)
    gallery = Gallery(
        index,
        [{"interaction_id": str(i), "object_id": "o", "sha256": "s"} for i in range(len(x))],
        7,
    )
    ref = gallery.save(LocalBlobStore(tmp_path))
    assert ref["nprobe"] == index.nprobe and ref["nlist"] == index.nlist
    loaded = Gallery.load(LocalBlobStore(tmp_path), ref)
    assert loaded.index.nprobe == index.nprobe and len(loaded) == len(x) and loaded.last_seq == 7
    # records that arrive later are added to the loaded index and found
    new = clustered(3, 16, 100, 0.5, 6)
    loaded.add(
        new, [{"interaction_id": f"new-{i}", "object_id": "o", "sha256": "s"} for i in range(3)], 8
    )
    assert [loaded.search(v, 1)[0]["interaction_id"] for v in new] == ["new-0", "new-1", "new-2"]


# --- additions since the index was built: persisted, so that every API process holds the same ---


class CountingEngine:
    """Stands in for the ONNX engine: a 4x4 thumbnail as the vector; counts what it embeds."""

    dim = 48

    def __init__(self, model_id: str):
        self.model_id, self.embedded = model_id, 0

    def network_input(self, rgb):
        import cv2

        return cv2.resize(rgb, (4, 4), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()

    def embed_inputs(self, inputs):
        self.embedded += len(inputs)
        return inputs + 1.0


@pytest.fixture(params=["sqlite", "postgres"])
def store(request, tmp_path):
    import psycopg

    from curiosity.service.config import Settings
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.db import Database
    from curiosity.service.storage.tables import TrainedModel
    from tests.conftest import PG_ADMIN_URL

    # a database of this test's own (its blobs are too)
    name = f"curiosity_test_{uuid.uuid4().hex[:12]}"
    if request.param == "postgres":
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    url = (
        f"sqlite:///{tmp_path}/curiosity.db"
        if request.param == "sqlite"
        else f"{PG_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
    )
    settings = Settings(
        data_dir=tmp_path,
        database_url=url,
        auto_migrate=True,
        blob_url=f"file://{tmp_path}/blobs",
        gallery_settle_s=0,
    )
    db, model_id = Database(settings), str(uuid.uuid4())
    with db.session() as session:
        session.add(TrainedModel(id=model_id, preset="cpu", config={}))
        session.commit()
    yield db, make_blob_store(settings), settings, model_id
    db.dispose()
    if request.param == "postgres":
        with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def send(db, blobs, seeds) -> None:
    from curiosity.service.interactions.ingest import CREATED, ImagePart, Submission, ingest
    from tests.support import record

    subs = []
    for seed in seeds:
        rec, images = record(["grasp", "views", "push", "poke"][seed % 4], seed=seed)
        subs.append(
            Submission(
                record=None,
                record_json=json.dumps(rec),
                images=[ImagePart(r, d) for r, d in images],
            )
        )
    assert {o.status for o in ingest(db, blobs, subs)} == {CREATED}


def index_now(db, blobs, engine) -> dict:
    """What the index job does: every stored image, embedded, indexed and saved."""
    from curiosity.service.serving.gallery import embed_images, settled_seq, stored_images

    with db.read() as session:
        last = settled_seq(session, settle_s=0)
        rows = stored_images(session, up_to_seq=last)
    vectors, gallery_rows, _ = embed_images(engine, blobs, rows)
    return Gallery(
        build_index(l2_normalize(vectors), ann_threshold=10_000), gallery_rows, last
    ).save(blobs)


def process(db, blobs, settings, model_id, ref):
    """An API process's serving state: its own engine and the gallery loaded from the index."""
    from curiosity.service.serving.model_server import ModelServer

    return ModelServer(db, blobs, settings), CountingEngine(model_id), Gallery.load(blobs, ref)


def answers(gallery: Gallery, queries: np.ndarray) -> list:
    return [
        [(n["interaction_id"], n["sha256"], round(n["score"], 6)) for n in gallery.search(q, 5)]
        for q in queries
    ]


def test_what_one_process_adds_every_other_applies_without_embedding(store):
    db, blobs, settings, model_id = store
    send(db, blobs, range(6))
    ref = index_now(db, blobs, CountingEngine(model_id))
    send(db, blobs, range(100, 105))  # after the index: 1 + 3 + 2 + 1 + 1 images

    server_a, engine_a, gallery_a = process(db, blobs, settings, model_id, ref)
    server_a._catch_up(engine_a, gallery_a)
    assert engine_a.embedded == 8 and len(gallery_a) == ref["count"] + 8
    server_b, engine_b, gallery_b = process(db, blobs, settings, model_id, ref)
    server_b._catch_up(engine_b, gallery_b)
    assert (
        engine_b.embedded == 0
        and gallery_b.rows == gallery_a.rows
        and gallery_b.last_seq == gallery_a.last_seq
    )

    send(db, blobs, range(200, 203))  # 6 images; now the other one takes them in first
    server_b._catch_up(engine_b, gallery_b)
    server_a._catch_up(engine_a, gallery_a)
    assert (engine_a.embedded, engine_b.embedded) == (8, 6) and gallery_a.rows == gallery_b.rows

    # one started later holds the same from the chain, having embedded nothing
    server_c, engine_c, gallery_c = process(db, blobs, settings, model_id, ref)
    server_c._catch_up(engine_c, gallery_c)
    assert engine_c.embedded == 0 and gallery_c.rows == gallery_a.rows
    queries = np.random.default_rng(0).standard_normal((6, CountingEngine.dim)).astype(np.float32)
    assert answers(gallery_c, queries) == answers(gallery_a, queries) == answers(gallery_b, queries)
    np.testing.assert_array_equal(
        gallery_c.index.reconstruct_n(0, len(gallery_c)),
        gallery_a.index.reconstruct_n(0, len(gallery_a)),
    )


def test_two_processes_embedding_the_same_records_at_once_end_alike(store, monkeypatch):
    """Both embedded the records before either linked its addition: the second to link loses, adds
    nothing, and applies the winner's at its next refresh."""
    from curiosity.service.serving import model_server

    db, blobs, settings, model_id = store
    send(db, blobs, range(4))
    ref = index_now(db, blobs, CountingEngine(model_id))
    send(db, blobs, range(10, 13))  # 4 images
    server_a, engine_a, gallery_a = process(db, blobs, settings, model_id, ref)
    server_b, engine_b, gallery_b = process(db, blobs, settings, model_id, ref)
    with monkeypatch.context() as m:  # b read the chain before a linked: it saw nothing there
        m.setattr(model_server, "chained_additions", lambda *a: [])
        server_a._catch_up(engine_a, gallery_a)
        before = list(gallery_b.rows)
        server_b._catch_up(engine_b, gallery_b)
    assert (
        engine_b.embedded == engine_a.embedded == 4 and gallery_b.rows == before
    )  # lost: nothing added
    server_b._catch_up(engine_b, gallery_b)
    assert engine_b.embedded == 4 and gallery_b.rows == gallery_a.rows


def test_records_are_taken_in_once_settled(store):
    """A record whose seq is lower than a visible one's may still be committing (PostgreSQL draws
    seqs before commit): the gallery stops before any record received less than settle_s ago."""
    from sqlalchemy import select, update

    from curiosity.service.serving.gallery import settled_seq
    from curiosity.service.storage.tables import Interaction
    from curiosity.service.timestamps import utcnow

    db, blobs, _, _ = store
    send(db, blobs, range(3))
    with db.session() as session:
        seqs = list(session.scalars(select(Interaction.seq).order_by(Interaction.seq)))
        session.execute(update(Interaction).values(received_at=utcnow().replace(year=2020)))
        session.execute(
            update(Interaction).where(Interaction.seq == seqs[1]).values(received_at=utcnow())
        )
        session.commit()
    with db.read() as session:
        assert (
            settled_seq(session, settle_s=60) == seqs[0]
        )  # not past the young one, though the third is old
        assert settled_seq(session, settle_s=60, after_seq=seqs[1]) == seqs[2]
        assert settled_seq(session, settle_s=0) == seqs[2]


def test_the_orphan_sweep_keeps_every_gallery_and_addition(store):
    from curiosity.service.models import registry
    from curiosity.service.storage.sweep import sweep_orphans

    db, blobs, settings, model_id = store
    send(db, blobs, range(4))
    ref = index_now(db, blobs, CountingEngine(model_id))
    with db.session() as session:
        registry.update_model(session, model_id, gallery=ref)
    send(db, blobs, range(10, 13))
    server, engine, gallery = process(db, blobs, settings, model_id, ref)
    server._catch_up(engine, gallery)
    orphan = blobs.put("ab" * 32, b"written before a record that never committed")
    with db.session() as session:
        assert sweep_orphans(session, blobs, grace_s=0) == ["ab" * 32] and orphan
    server_b, engine_b, gallery_b = process(
        db, blobs, settings, model_id, ref
    )  # all of it still loads
    server_b._catch_up(engine_b, gallery_b)
    assert engine_b.embedded == 0 and gallery_b.rows == gallery.rows


# --- a stored image that cannot be read back never stops the index or the gallery ---------------


def spoil(blobs, sha: str, how: str) -> None:
    """Put a stored image wrong after its record was accepted: its file deleted from the blob
    folder, or overwritten with bytes that do not decode."""
    path = blobs.root / sha[:2] / sha[2:4] / sha
    if how == "missing":
        path.unlink()
    else:
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)


def is_reason(reason: str, sha: str, how: str) -> bool:
    """The reason names the image and says what is wrong with it: gone, or bytes that are not it
    (the blob store may find them so by their hash, or the decoder by failing)."""
    said = {"missing": ("missing",), "corrupt": ("does not decode", "corrupt")}[how]
    return reason.startswith(f"its image {sha[:12]} ") and any(word in reason for word in said)


def unreadable_in_gallery() -> float:
    from prometheus_client import REGISTRY

    # registers the figure, as the API app does
    import curiosity.service.jobs.collector  # noqa: F401

    return REGISTRY.get_sample_value("curiosity_unreadable_images_total", {"stage": "gallery"})


def test_a_record_whose_image_is_missing_or_corrupt_is_left_out_of_the_index_and_named(store):
    from curiosity.service.serving.gallery import embed_images, stored_images

    db, blobs, _, model_id = store
    send(db, blobs, range(8))  # grasp, views (3 images), push (2), poke, twice over: 14 images
    with db.read() as session:
        rows = stored_images(session)
    lost = next(r for r in rows if r.kind == "grasp")
    corrupt = [r for r in rows if r.kind == "views"][1]  # the second of a record's three views
    spoil(blobs, lost.sha256, "missing")
    spoil(blobs, corrupt.sha256, "corrupt")
    engine = CountingEngine(model_id)
    vectors, gallery_rows, skipped = embed_images(
        engine, blobs, rows, batch=2
    )  # the record split over batches

    named: dict[
        str, str
    ] = {}  # every record holding a spoiled image (records can share one), named once
    for r in rows:
        if r.sha256 in (lost.sha256, corrupt.sha256):
            named.setdefault(r.id, r.sha256)
    assert {lost.id, corrupt.id} <= set(named)
    assert sorted((s["id"], s["image"]) for s in skipped) == sorted(named.items())
    reasons = {s["image"]: s["reason"] for s in skipped}
    assert is_reason(reasons[lost.sha256], lost.sha256, "missing")
    assert is_reason(reasons[corrupt.sha256], corrupt.sha256, "corrupt")
    kept = [r for r in rows if r.id not in named]  # the views record's other two views go too
    assert [(g["interaction_id"], g["sha256"]) for g in gallery_rows] == [
        (r.id, r.sha256) for r in kept
    ]
    assert 0 < len(kept) <= len(rows) - 4 and vectors.shape == (len(kept), engine.dim)
    # each vector is its own row's image
    from curiosity.service.interactions.images import decode

    expected = np.stack([engine.network_input(decode(blobs.get(r.sha256))) + 1.0 for r in kept])
    np.testing.assert_array_equal(vectors, expected)


def test_an_unreadable_image_never_stops_the_gallery_additions(store, caplog):
    """Records that arrive after the index, one of whose images does not decode: the gallery takes
    in the others, names the bad one in the log and counts it, and moves on past it, in every
    process; an addition that holds nothing at all still moves the chain on."""
    from curiosity.service.serving.gallery import stored_images

    db, blobs, settings, model_id = store
    send(db, blobs, range(4))
    ref = index_now(db, blobs, CountingEngine(model_id))
    send(db, blobs, range(10, 14))
    with db.read() as session:
        new = stored_images(session, after_seq=ref["last_seq"])
    bad = next(r for r in new if r.kind == "push")
    spoil(blobs, bad.sha256, "corrupt")
    counted = unreadable_in_gallery()

    server_a, engine_a, gallery_a = process(db, blobs, settings, model_id, ref)
    with caplog.at_level("WARNING", logger="curiosity.serving"):
        server_a._catch_up(engine_a, gallery_a)
    ids = {row["interaction_id"] for row in gallery_a.rows}
    assert bad.id not in ids and {r.id for r in new} - {bad.id} <= ids
    assert gallery_a.last_seq == new[-1].seq and unreadable_in_gallery() == counted + 1
    (line,) = [r.getMessage() for r in caplog.records if bad.id in r.getMessage()]
    assert line.startswith(f"gallery: record {bad.id} (push) left out: ") and is_reason(
        line.split("left out: ")[1], bad.sha256, "corrupt"
    )
    server_b, engine_b, gallery_b = process(db, blobs, settings, model_id, ref)
    server_b._catch_up(engine_b, gallery_b)  # applies what a took in, tries nothing again
    assert (
        engine_b.embedded == 0
        and gallery_b.rows == gallery_a.rows
        and unreadable_in_gallery() == counted + 1
    )

    send(db, blobs, [20])  # a grasp whose only image is gone: an addition of nothing
    with db.read() as session:
        (gone_row,) = stored_images(session, after_seq=gallery_a.last_seq)
    spoil(blobs, gone_row.sha256, "missing")
    server_a._catch_up(engine_a, gallery_a)
    size = len(gallery_a)
    assert gallery_a.last_seq == gone_row.seq and size == len(gallery_b)
    send(db, blobs, [24])  # and what comes after it goes in as ever (a grasp: one image)
    for server, engine, gallery in (
        (server_a, engine_a, gallery_a),
        (server_b, engine_b, gallery_b),
    ):
        server._catch_up(engine, gallery)
    assert gallery_b.rows == gallery_a.rows and len(gallery_a) == size + 1
    assert engine_b.embedded == 0 and unreadable_in_gallery() == counted + 2
