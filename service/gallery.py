"""The retrieval gallery: a FAISS index over one model's fc7 vectors of the stored images.

Vectors are L2-normalised, so inner product is cosine similarity. Small galleries use an exact
index; past `ann_threshold` vectors an IVF index (approximate: `nprobe` of its lists searched)
answers in a fraction of the time. How many lists a query must search for a given recall depends
on how the vectors are spread, so unless `nprobe` is fixed it is tuned when the index is built:
the fewest lists for which the gallery's own vectors, as queries, find `recall` of their exact
top 10. The index and its row -> image table persist in the blob store."""

import json
import threading
from dataclasses import dataclass, field

import faiss
import numpy as np

from service.storage.blobs import BlobStore, sha256_hex


def normalise(vectors: np.ndarray) -> np.ndarray:
    v = np.ascontiguousarray(vectors, dtype=np.float32)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def build_index(vectors: np.ndarray, *, ann_threshold: int, nprobe: int = 0, recall: float = 0.95) -> faiss.Index:
    """An index over normalised `vectors`: exact below the threshold, IVF above it, searching
    `nprobe` lists (0: tuned for `recall`, see tune_nprobe)."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)
    n, dim = vectors.shape
    if n < ann_threshold:
        index = faiss.IndexFlatIP(dim)
        if n:
            index.add(vectors)
        return index
    nlist = int(4 * np.sqrt(n))
    # The list centres are kept in float16: finding a query's lists scans all of them, most of a
    # query's time at fc7 sizes, and half the bytes made it 2-3x faster (100K x 4096).
    quantizer = faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT)
    index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
    index.clustering_index = faiss.IndexFlatIP(dim)  # k-means itself in float32
    rng = np.random.default_rng(0)
    index.train(vectors[rng.choice(n, size=min(n, 64 * nlist), replace=False)])
    # the first assignment in one matrix product against the centres (a batch scan of float16
    # codes is slower); later additions go through the quantizer
    centres = quantizer.reconstruct_n(0, nlist)
    lists = faiss.knn(vectors, centres, 1, metric=faiss.METRIC_INNER_PRODUCT)[1][:, 0].astype(np.int64)
    index.add_core(n, faiss.swig_ptr(vectors), None, faiss.swig_ptr(lists))
    index.nprobe = nprobe or tune_nprobe(index, vectors, recall)[0]
    return index


def tune_nprobe(index: faiss.IndexIVF, vectors: np.ndarray, recall: float, k: int = 10,
                queries: int = 200) -> tuple[int, float]:
    """The fewest lists (a power of two) for which `queries` of the indexed vectors find `recall`
    of their exact top `k` (each query's own row left out), and the recall reached."""
    n = len(vectors)
    picks = np.random.default_rng(1).choice(n, size=min(queries, n), replace=False)
    q = vectors[picks]

    def others(ids: np.ndarray) -> list[set]:
        return [set(row[(row != own) & (row >= 0)][:k].tolist()) for row, own in zip(ids, picks)]

    exact = others(faiss.knn(q, vectors, k + 1, metric=faiss.METRIC_INNER_PRODUCT)[1])
    nprobe = 1
    while True:
        index.nprobe = nprobe
        found = others(index.search(q, k + 1)[1])
        reached = float(np.mean([len(f & e) / max(1, len(e)) for f, e in zip(found, exact)]))
        if reached >= recall or nprobe >= index.nlist:
            return nprobe, reached
        nprobe = min(2 * nprobe, index.nlist)


@dataclass
class Gallery:
    """An index and, row by row, which stored image each vector is."""

    index: faiss.Index
    rows: list[dict] = field(default_factory=list)  # {"interaction_id", "object_id", "sha256"}
    last_seq: int = 0  # the newest interaction whose images are in
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def dim(self) -> int:
        return self.index.d

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, vectors: np.ndarray, rows: list[dict], last_seq: int) -> None:
        with self._lock:
            if len(rows):
                self.index.add(normalise(vectors))
                self.rows.extend(rows)
            self.last_seq = max(self.last_seq, last_seq)

    def search(self, query: np.ndarray, k: int) -> list[dict]:
        # one query at a time gains nothing from OpenMP threads; measured 4x slower with two on a
        # busy machine (the setting is per calling thread, so it is made here, on the search thread)
        faiss.omp_set_num_threads(1)
        with self._lock:
            if not self.rows:
                return []
            scores, ids = self.index.search(normalise(query[None]), min(k, len(self.rows)))
            return [{**self.rows[i], "score": float(s)} for s, i in zip(scores[0], ids[0]) if i >= 0]

    def save(self, blobs: BlobStore) -> dict:
        """Persist; the reference a model row keeps."""
        with self._lock:
            index_bytes = faiss.serialize_index(self.index).tobytes()
            rows_bytes = json.dumps({"rows": self.rows, "last_seq": self.last_seq}).encode()
        ref = {"index": sha256_hex(index_bytes), "rows": sha256_hex(rows_bytes), "count": len(self.rows),
               "last_seq": self.last_seq, "kind": type(self.index).__name__}
        if isinstance(self.index, faiss.IndexIVF):
            ref |= {"nlist": self.index.nlist, "nprobe": self.index.nprobe}
        blobs.put_many({ref["index"]: index_bytes, ref["rows"]: rows_bytes})
        return ref

    @classmethod
    def load(cls, blobs: BlobStore, ref: dict) -> "Gallery":
        index = faiss.deserialize_index(np.frombuffer(blobs.get(ref["index"]), dtype=np.uint8))
        table = json.loads(blobs.get(ref["rows"]))
        return cls(index=index, rows=table["rows"], last_seq=table["last_seq"])

