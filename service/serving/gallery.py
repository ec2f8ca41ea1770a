"""The retrieval gallery: a FAISS index over one model's fc7 vectors of the stored images.

Vectors are L2-normalized, so inner product is cosine similarity. Small galleries use an exact
index; past `ann_threshold` vectors an IVF index (approximate: `nprobe` of its lists searched)
answers in a fraction of the time. How many lists a query must search for a given recall depends
on how the vectors are spread, so unless `nprobe` is fixed it is tuned when the index is built:
the fewest lists for which the gallery's own vectors, as queries, find `recall` of their exact
top 10. The index and its row -> image table persist in the blob store.

What goes in is the same everywhere: `stored_images` lists the stored images in arrival order and
`embed_images` embeds them with the served model's own engine (the index job builds a gallery from
all of them, an API process extends it with those that arrived since). A record one of whose
images cannot be read back (its blob missing, its bytes not decoding:
service/interactions/stored.py) is left out whole and named, and the gallery goes on past it.

What an API process adds after the index was built persists too, as a chain of additions (a table
row each, `GalleryAddition`, with its vectors and rows in the blob store): every process applies
the chain before it embeds anything itself, and adds a link only where none starts yet (the unique
constraint decides between two processes that embedded the same records at once; the loser applies
the winner's). So all API processes, and one started later, hold the same vectors in the same
order and answer the same neighbours, and none embeds what another already did. Records are taken
in once they are `settle_s` old (`settled_seq`): on PostgreSQL a record's seq is drawn before its
transaction commits, so a younger, higher one can be visible while a lower one is not yet.

What comes out is checked against the database: a record deleted or quarantined after its images
went in is never answered (`gone` finds such rows among a search's answers; the gallery then
skips them for good)."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import TYPE_CHECKING, Any

import faiss
import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from curiosity.service.interactions.stored import Unreadable, read_image, skip_note
from curiosity.service.storage.blobs import BlobStore, sha256_hex
from curiosity.service.storage.tables import GalleryAddition, Interaction, InteractionImage
from curiosity.service.timestamps import utcnow

if TYPE_CHECKING:
    from curiosity.service.serving.onnx_engine import Engine


def l2_normalize(vectors: np.ndarray) -> np.ndarray:
    """Each row scaled to unit length (inner product = cosine similarity)."""
    v = np.ascontiguousarray(vectors, dtype=np.float32)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def build_index(
    vectors: np.ndarray, *, ann_threshold: int, nprobe: int = 0, recall: float = 0.95
) -> faiss.Index:
    """An index over L2-normalized `vectors`: exact below the threshold, IVF above it, searching
    `nprobe` lists (0: tuned for `recall`, see tune_nprobe)."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)
    n, dim = vectors.shape
    if n < ann_threshold:
        flat = faiss.IndexFlatIP(dim)
        if n:
            flat.add(vectors)
        return flat
    nlist = int(4 * np.sqrt(n))
    # The list centres are kept in float16: finding a query's lists scans all of them, most of a
    # query's time at fc7 sizes, and half the bytes made it 2-3x faster (100K x 4096).
    quantizer = faiss.IndexScalarQuantizer(
        dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT
    )
    index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
    index.clustering_index = faiss.IndexFlatIP(dim)  # k-means itself in float32
    rng = np.random.default_rng(0)
    index.train(vectors[rng.choice(n, size=min(n, 64 * nlist), replace=False)])
    # the first assignment in one matrix product against the centres (a batch scan of float16
    # codes is slower); later additions go through the quantizer
    centres = quantizer.reconstruct_n(0, nlist)
    lists = faiss.knn(vectors, centres, 1, metric=faiss.METRIC_INNER_PRODUCT)[1][:, 0].astype(
        np.int64
    )
    index.add_core(n, faiss.swig_ptr(vectors), None, faiss.swig_ptr(lists))
    index.nprobe = nprobe or tune_nprobe(index, vectors, recall)[0]
    return index


def tune_nprobe(
    index: faiss.IndexIVF, vectors: np.ndarray, recall: float, k: int = 10, queries: int = 200
) -> tuple[int, float]:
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


# what a neighbour can be filtered by (a gallery row carries each; rows of galleries built before
# the filters existed lack them, and match no filter on them)
FILTERS = ("object_id", "kind", "robot_id", "split", "category")


@dataclass
class Gallery:
    """An index and, row by row, which stored image each vector is."""

    index: faiss.Index
    rows: list[dict] = field(
        default_factory=list
    )  # {"interaction_id", "object_id", "sha256", "kind", ...}
    last_seq: int = 0  # the newest interaction whose images are in
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _by_sha: dict[str, set[str]] = field(
        default_factory=dict, repr=False
    )  # image -> the interactions holding it
    _gone: set[tuple] = field(
        default_factory=set, repr=False
    )  # row_key of rows whose record was deleted or quarantined

    def __post_init__(self) -> None:
        self._index_rows(self.rows)

    def _index_rows(self, rows: list[dict]) -> None:
        for row in rows:
            self._by_sha.setdefault(row["sha256"], set()).add(row["interaction_id"])

    def interactions_with(self, sha256: str) -> set[str]:
        """The stored interactions one of whose images has these bytes."""
        with self._lock:
            return set(self._by_sha.get(sha256, ()))

    @property
    def dim(self) -> int:
        return self.index.d

    def __len__(self) -> int:
        return len(self.rows)

    def forget(self, keys: set[tuple]) -> None:
        """Never answer these rows again (their records were deleted or quarantined)."""
        with self._lock:
            self._gone |= keys

    def add(self, vectors: np.ndarray, rows: list[dict], last_seq: int) -> None:
        with self._lock:
            if len(rows):
                self.index.add(l2_normalize(vectors))
                self.rows.extend(rows)
                self._index_rows(rows)
            self.last_seq = max(self.last_seq, last_seq)

    def search(
        self,
        query: np.ndarray,
        k: int,
        *,
        keep: Callable[[dict], bool] | None = None,
        min_score: float | None = None,
    ) -> list[dict]:
        """The `k` nearest rows, best first, each with its cosine `score`; only rows that `keep`
        accepts, that score at least `min_score`, and that were not forgotten. With a filter (or
        forgotten rows) the index is searched for more rows, doubling, until `k` pass or the whole
        gallery has been seen."""
        # one query at a time gains nothing from OpenMP threads; measured 4x slower with two on a
        # busy machine (the setting is per calling thread, so it is made here, on the search thread)
        faiss.omp_set_num_threads(1)
        q = l2_normalize(query[None])
        with self._lock:
            n = len(self.rows)
            fetch = min(k, n)
            while fetch:
                scores, ids = self.index.search(q, fetch)
                found = []
                for s, i in zip(scores[0], ids[0]):
                    if i < 0 or (min_score is not None and s < min_score):
                        continue
                    row = self.rows[i]
                    if (keep is None or keep(row)) and (
                        not self._gone or row_key(row) not in self._gone
                    ):
                        found.append({**row, "score": float(s)})
                worst = scores[0][-1] if len(scores[0]) else -1.0
                exhausted = fetch >= n or (min_score is not None and worst < min_score)
                if len(found) >= k or exhausted:
                    return found[:k]
                fetch = min(2 * fetch, n)
            return []

    def save(self, blobs: BlobStore) -> dict:
        """Persist; the reference a model row keeps."""
        with self._lock:
            index_bytes = faiss.serialize_index(self.index).tobytes()
            rows_bytes = json.dumps({"rows": self.rows, "last_seq": self.last_seq}).encode()
        ref: dict[str, Any] = {
            "index": sha256_hex(index_bytes),
            "rows": sha256_hex(rows_bytes),
            "count": len(self.rows),
            "last_seq": self.last_seq,
            "kind": type(self.index).__name__,
        }
        if isinstance(self.index, faiss.IndexIVF):
            ref |= {"nlist": self.index.nlist, "nprobe": self.index.nprobe}
        blobs.put_many({ref["index"]: index_bytes, ref["rows"]: rows_bytes})
        return ref

    @classmethod
    def load(cls, blobs: BlobStore, ref: dict) -> "Gallery":
        index = faiss.deserialize_index(np.frombuffer(blobs.get(ref["index"]), dtype=np.uint8))
        table = json.loads(blobs.get(ref["rows"]))
        return cls(index=index, rows=table["rows"], last_seq=table["last_seq"])


def settled_seq(session: Session, *, settle_s: float, after_seq: int = 0) -> int:
    """The newest seq up to which every visible record after `after_seq` was received at least
    `settle_s` ago: what a gallery may take in now without skipping a record that commits late."""
    cutoff = utcnow() - timedelta(seconds=settle_s)
    young = session.scalar(
        select(func.min(Interaction.seq)).where(
            Interaction.seq > after_seq, Interaction.received_at > cutoff
        )
    )
    if young is not None:
        return young - 1
    return session.scalar(select(func.max(Interaction.seq))) or 0


def row_key(row: dict) -> tuple:
    """What tells one gallery row from every other, over deletions and resends of an id: its
    record's id and seq (rows of galleries built before rows kept their seq have None) and image."""
    return row["interaction_id"], row.get("seq"), row["sha256"]


def gone(session: Session, rows: list[dict]) -> set[tuple]:
    """row_key of each of `rows` whose record is deleted or quarantined (or whose id now names
    another record: deleted and sent again): one query for all of them."""
    ids = {row["interaction_id"] for row in rows}
    if not ids:
        return set()
    live = session.execute(
        select(Interaction.id, Interaction.seq, InteractionImage.sha256)
        .join(InteractionImage, InteractionImage.interaction_seq == Interaction.seq)
        .where(Interaction.id.in_(ids), Interaction.quarantined_at.is_(None))
    ).all()
    alive = {(i, seq, sha) for i, seq, sha in live} | {(i, None, sha) for i, _, sha in live}
    return {row_key(row) for row in rows} - alive


def stored_images(
    session: Session, *, after_seq: int = 0, up_to_seq: int | None = None, limit: int | None = None
) -> list:
    """(seq, id, object_id, sha256, kind, robot_id, meta) of every stored image of the records
    after `after_seq` (up to `up_to_seq`) that no admin quarantined, in arrival order and, within
    a record, in the order of its images."""
    query = (
        select(
            Interaction.seq,
            Interaction.id,
            Interaction.object_id,
            InteractionImage.sha256,
            Interaction.kind,
            Interaction.robot_id,
            Interaction.meta,
        )
        .join(InteractionImage, InteractionImage.interaction_seq == Interaction.seq)
        .where(Interaction.seq > after_seq, Interaction.quarantined_at.is_(None))
        .order_by(Interaction.seq, InteractionImage.position)
    )
    if up_to_seq is not None:
        query = query.where(Interaction.seq <= up_to_seq)
    if limit is not None:
        query = query.limit(limit)
    return list(session.execute(query).all())


def embed_images(
    engine: Engine,
    blobs: BlobStore,
    rows: list,
    *,
    batch: int = 64,
    on_batch: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, list[dict], list[dict]]:
    """fc7 of each row's image (decoded and prepared as in training, up to `batch` images an ONNX
    Runtime call), the gallery rows that name them, and a note (skip_note) for each record left
    out because one of its images cannot be read; `on_batch(done)` after each batch."""
    vectors = np.zeros((len(rows), engine.dim), np.float32)
    skipped: dict[int, dict] = {}  # seq -> note
    for start in range(0, len(rows), batch):
        inputs, at = [], []
        for i in range(start, min(start + batch, len(rows))):
            r = rows[i]
            if r.seq in skipped:
                continue
            try:
                inputs.append(engine.network_input(read_image(blobs, r.sha256)))
                at.append(i)
            except Unreadable as e:
                skipped[r.seq] = skip_note(r.id, r.kind, e)
        if inputs:
            vectors[at] = engine.embed_inputs(np.stack(inputs))
        if on_batch is not None:
            on_batch(min(start + batch, len(rows)))
    keep = [i for i, r in enumerate(rows) if r.seq not in skipped]  # a record's earlier images too
    return vectors[keep], [gallery_row(rows[i]) for i in keep], list(skipped.values())


def gallery_row(r) -> dict:
    """What a neighbour says about its image, what it can be filtered by, and (`seq`, not
    answered) which stored record it is."""
    meta = r.meta if isinstance(r.meta, dict) else {}
    return {
        "interaction_id": r.id,
        "seq": r.seq,
        "object_id": r.object_id,
        "sha256": r.sha256,
        "kind": r.kind,
        "robot_id": r.robot_id,
        "split": _text(meta.get("split")),
        "category": _text(meta.get("category")),
    }


def _text(value) -> str | None:
    return None if value is None else str(value)


# --- additions since the index was built: persisted, chained, shared by every API process ---------


def put_addition(blobs: BlobStore, vectors: np.ndarray, rows: list[dict]) -> dict:
    """Store an addition's vectors (float32, as embedded) and rows; their blob keys and count."""
    vector_bytes = np.ascontiguousarray(vectors, dtype="<f4").tobytes()
    rows_bytes = json.dumps(rows).encode()
    keys: dict[str, Any] = {
        "vectors": sha256_hex(vector_bytes),
        "rows": sha256_hex(rows_bytes),
        "count": len(rows),
    }
    blobs.put_many({keys["vectors"]: vector_bytes, keys["rows"]: rows_bytes})
    return keys


def get_addition(blobs: BlobStore, addition: GalleryAddition) -> tuple[np.ndarray, list[dict]]:
    rows = json.loads(blobs.get(addition.rows))
    if not addition.count:  # every record it covers was left out: it only moves the chain on
        return np.zeros((0, 0), np.float32), rows
    vectors = np.frombuffer(blobs.get(addition.vectors), dtype="<f4").reshape(addition.count, -1)
    return vectors, rows


def chained_additions(session: Session, model_id: str, last_seq: int) -> list[GalleryAddition]:
    """The additions that continue a gallery of `model_id` holding the records up to `last_seq`,
    in order: the one starting there, the one starting where that one ends, and so on."""
    found = session.scalars(
        select(GalleryAddition)
        .where(GalleryAddition.model_id == model_id, GalleryAddition.after_seq >= last_seq)
        .order_by(GalleryAddition.after_seq)
    ).all()
    chain = []
    for addition in found:
        if addition.after_seq == last_seq:
            chain.append(addition)
            last_seq = addition.last_seq
    return chain


def record_addition(
    session: Session, model_id: str, *, after_seq: int, last_seq: int, keys: dict
) -> bool:
    """Link an addition into the model's chain; False when another process linked one starting at
    `after_seq` first (then that one is what every process applies)."""
    session.add(
        GalleryAddition(
            model_id=model_id,
            after_seq=after_seq,
            last_seq=last_seq,
            count=keys["count"],
            vectors=keys["vectors"],
            rows=keys["rows"],
        )
    )
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        return False
    return True
