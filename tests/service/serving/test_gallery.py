"""The gallery's index: exact when small, IVF past the threshold with nprobe tuned for a recall."""

import faiss
import numpy as np

from service.serving.gallery import Gallery, build_index, l2_normalize, tune_nprobe


def clustered(n: int, dim: int, clusters: int, spread: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = np.random.default_rng(99).standard_normal((clusters, dim)).astype(np.float32)
    return l2_normalize(centres[rng.integers(0, clusters, n)] + spread * rng.standard_normal((n, dim)).astype(np.float32))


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
    from service.storage.blobs import LocalBlobStore

    x = clustered(12_000, 16, 100, 0.5, 5)
    index = build_index(x, ann_threshold=10_000)
    gallery = Gallery(index, [{"interaction_id": str(i), "object_id": "o", "sha256": "s"} for i in range(len(x))], 7)
    ref = gallery.save(LocalBlobStore(tmp_path))
    assert ref["nprobe"] == index.nprobe and ref["nlist"] == index.nlist
    loaded = Gallery.load(LocalBlobStore(tmp_path), ref)
    assert loaded.index.nprobe == index.nprobe and len(loaded) == len(x) and loaded.last_seq == 7
    # records that arrive later are added to the loaded index and found
    new = clustered(3, 16, 100, 0.5, 6)
    loaded.add(new, [{"interaction_id": f"new-{i}", "object_id": "o", "sha256": "s"} for i in range(3)], 8)
    assert [loaded.search(v, 1)[0]["interaction_id"] for v in new] == ["new-0", "new-1", "new-2"]
