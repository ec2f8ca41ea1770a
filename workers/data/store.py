"""From a job's dataset snapshot (the database and blob store) to the arrays training takes.

Grasp patches are cropped around (u, v) with the executed angle's bin as the label; push actions
and poke lines are the regression targets (standardised later, in training); identity positives
are the views of one interaction (a push's before and after are not: the same camera, light and
table a few pixels apart teach near-duplicate matching, not retrieval). Objects are split by a hash
of their id into train and validation; the eval split (held-out objects) is never training data.

`training_data` and `eval_data` take any rows with the Interaction fields and a `get(sha)` for
image bytes, so an experiment can build the very same arrays without a database
(bench/representation.py).

Records are taken in one canonical order, by record id, whatever order they arrived in (their
`seq`): the arrays, identity's groups, the validation cap and so every batch are a function of the
set of records, which `fingerprint` names (docs/design.md, "Reproducibility").

A training job does not hold its images: `stream_training_data` reads the snapshot in pages
(in id order) into a compact index (labels and image hashes, numpy arrays, about 100 bytes a
record) and gives a `StreamingData`, whose images are fetched from the blob store and decoded when
a batch asks for them, in the loader processes (workers/train.py), with a bounded cache of decoded
images. How a stored image becomes a network input is `training_input`, one
function for both paths."""

import hashlib
import logging
import os
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Iterator

import numpy as np
from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from curiosity.service import preprocess
from curiosity.service.interactions.splits import is_validation
from curiosity.service.interactions.stored import Unreadable, read_image, skip_note
from curiosity.service.jobs.presets import TrainConfig
from curiosity.service.storage.blobs import BlobStore
from curiosity.service.storage.tables import Interaction, JobRecord
from curiosity.workers.data.arrays import EvalData, Examples, TrainingData
from curiosity.workers.data.usable import add_or_skip, unusable

log = logging.getLogger("curiosity.worker")
# validation records per kind a streamed job keeps in memory (its heads' figures)
VALIDATION_MAX = 2000


def training_input(
    img: np.ndarray, cfg: TrainConfig, grasp_at: tuple[float, float] | None = None
) -> np.ndarray:
    """A decoded stored image as the network's input: the patch around a grasp
    point, or the whole image."""
    if grasp_at is not None:
        return preprocess.crop_patch(
            img, grasp_at[0], grasp_at[1], cfg.grasp_patch_px, cfg.input_size
        )
    return preprocess.to_input(img, cfg.input_size)


def _stack(images: list[np.ndarray]) -> np.ndarray | None:
    return np.stack(images) if images else None


class _Builder:
    """Accumulates one split's arrays."""

    def __init__(self, cfg: TrainConfig, blobs: BlobStore):
        self.cfg, self.blobs, self.size = cfg, blobs, cfg.input_size
        self.lists: dict[str, list] = defaultdict(list)
        self.groups = 0
        self.objects: dict[str, int] = {}  # object id -> its number in this split (grasp_objects)

    def image(self, sha: str) -> np.ndarray:
        return read_image(self.blobs, sha)

    def add(self, row: Interaction) -> None:
        """The row's examples, every one made before any list grows: a row that cannot be read (an
        image gone, a value the crop refuses) raises and leaves the builder as it was."""
        shas, cfg = [link.sha256 for link in row.images], self.cfg
        if row.kind == "grasp":
            new = {
                "grasp_patches": [training_input(self.image(shas[0]), cfg, (row.u, row.v))],
                "grasp_bins": [row.angle_bin],
                "grasp_success": [bool(row.success)],
                "grasp_objects": [
                    self.objects.setdefault(row.object_id or row.id, len(self.objects))
                ],
            }
        elif row.kind == "push":
            before, after = (training_input(self.image(s), cfg) for s in shas)
            new = {
                "push_before": [before],
                "push_after": [after],
                "push_actions": [
                    [row.x_start, row.y_start, row.x_final, row.y_final, row.z_height]
                ],
            }
        elif row.kind == "poke":
            new = {
                "poke_images": [training_input(self.image(shas[0]), cfg)],
                "poke_targets": [[row.poke_slope, row.poke_intercept]],
            }
        elif row.kind == "views":
            images = [training_input(self.image(s), cfg) for s in shas]
            new = {"identity_images": images, "identity_groups": [self.groups] * len(images)}
            self.groups += 1
        else:
            return
        for name, values in new.items():
            self.lists[name].extend(values)

    def build(self) -> TrainingData:
        L = self.lists
        arrays = {}
        for name in (
            "grasp_patches",
            "push_before",
            "push_after",
            "poke_images",
            "identity_images",
        ):
            arrays[name] = _stack(L[name])
        arrays["grasp_bins"] = np.array(L["grasp_bins"], np.int64) if L["grasp_bins"] else None
        arrays["grasp_success"] = np.array(L["grasp_success"], bool) if L["grasp_success"] else None
        arrays["grasp_objects"] = (
            np.array(L["grasp_objects"], np.int64) if L["grasp_objects"] else None
        )
        arrays["push_actions"] = (
            np.array(L["push_actions"], np.float32) if L["push_actions"] else None
        )
        arrays["poke_targets"] = (
            np.array(L["poke_targets"], np.float32) if L["poke_targets"] else None
        )
        arrays["identity_groups"] = (
            np.array(L["identity_groups"], np.int64) if L["identity_groups"] else None
        )
        # the auto-encoder baseline sees every stored image once
        arrays["ae_images"] = _stack(
            L["grasp_patches"]
            + L["push_before"]
            + L["push_after"]
            + L["poke_images"]
            + L["identity_images"]
        )
        return TrainingData(**arrays)


def canonical(rows) -> list:
    """Records in the canonical order, by id: the order they arrived in plays
    no part in training."""
    return sorted(rows, key=lambda row: row.id)


def fingerprint(ids: np.ndarray, content_hashes: np.ndarray) -> str:
    """What a set of records is: sha256 over their "id content_hash" lines in id order (bytes
    arrays in any order, as stored). The same records give the same fingerprint
    however they arrived."""
    order = np.argsort(ids, kind="stable")
    h = hashlib.sha256()
    for i, c in zip(ids[order].tolist(), content_hashes[order].tolist()):
        h.update(i + b" " + c + b"\n")
    return h.hexdigest()


def snapshot_order(session: Session, job_id: str) -> tuple[np.ndarray, str]:
    """The job's snapshot in canonical order: its records' seqs sorted by record id (here, so that
    no database collation decides), and its fingerprint. About 110 bytes a record."""
    seqs, ids, hashes = [np.zeros(0, np.int64)], [np.zeros(0, "S1")], [np.zeros(0, "S64")]
    result = session.execute(
        select(Interaction.seq, Interaction.id, Interaction.content_hash)
        .join(JobRecord, JobRecord.interaction_seq == Interaction.seq)
        .where(JobRecord.job_id == job_id)
        .execution_options(yield_per=65536)
    )
    for part in result.partitions():
        seqs.append(np.array([r[0] for r in part], np.int64))
        ids.append(np.array([r[1].encode() for r in part], "S"))
        hashes.append(np.array([r[2].encode() for r in part], "S64"))
    seqs_, ids_, hashes_ = np.concatenate(seqs), np.concatenate(ids), np.concatenate(hashes)
    return seqs_[np.argsort(ids_, kind="stable")], fingerprint(ids_, hashes_)


def _pages(session: Session, seqs: np.ndarray, page: int) -> Iterator[list]:
    """The records of `seqs`, `page` at a time, in that order; each page's rows
    let go before the next."""
    for start in range(0, len(seqs), page):
        chunk = seqs[start : start + page].tolist()
        at = {seq: k for k, seq in enumerate(chunk)}
        # the seqs inline (ints): a page may be larger than SQLite's limit on bound parameters
        seqs_in = Interaction.seq.in_(
            bindparam("seqs", chunk, expanding=True, literal_execute=True)
        )
        rows = session.scalars(select(Interaction).where(seqs_in)).all()
        yield sorted(rows, key=lambda row: at[row.seq])
        session.expunge_all()  # memory stays flat however many pages


def training_data(
    rows, blobs, cfg: TrainConfig, skipped: list | None = None
) -> tuple[TrainingData, TrainingData]:
    """(train, validation) from training records (in any order: they are taken in the canonical
    one), split by object; records that cannot train are left out and noted in `skipped`
    (workers/data/usable.py)."""
    train, val = _Builder(cfg, blobs), _Builder(cfg, blobs)
    for row in canonical(rows):
        # an unusable record is skipped and reported, never fatal
        add_or_skip(
            val if is_validation(row.object_id) else train, row, [] if skipped is None else skipped
        )
    return train.build(), val.build()


def load_training_data(
    session: Session, blobs: BlobStore, job_id: str, cfg: TrainConfig, skipped: list | None = None
) -> tuple[TrainingData, TrainingData]:
    """(train, validation) from the records the job's snapshot holds."""
    rows = session.scalars(
        select(Interaction)
        .join(JobRecord, JobRecord.interaction_seq == Interaction.seq)
        .where(JobRecord.job_id == job_id)
    )
    return training_data(rows, blobs, cfg, skipped)


class StreamingData(Examples):
    """A job's training examples as an index (labels and image hashes in memory); images fetched
    and decoded per batch, kept in a bounded least-recently-used cache of decoded inputs.
    `blob_store` makes this process's blob store: each loader process makes its own (an S3
    client must not cross a fork)."""

    def __init__(
        self,
        cfg: TrainConfig,
        blob_store: Callable[[], BlobStore],
        index: dict[str, np.ndarray],
        cache_bytes: int = 256 << 20,
    ):
        self.cfg, self.blob_store, self.cache_bytes = cfg, blob_store, cache_bytes
        self.keys = {
            name: index[name]
            for name in (
                "grasp_patches",
                "push_before",
                "push_after",
                "poke_images",
                "identity_images",
            )
            if name in index
        }  # sha256, S64
        self.grasp_at = index.get("grasp_at")  # (N, 2) float32 u, v
        self.seqs = {
            name: index[f"{name}_seq"] for name in self.keys
        }  # the record of each image (logs)
        self.grasp_bins, self.grasp_success = index.get("grasp_bins"), index.get("grasp_success")
        self.push_actions, self.poke_targets = index.get("push_actions"), index.get("poke_targets")
        self.identity_groups = index.get("identity_groups")
        self._cache: OrderedDict = OrderedDict()
        self._cached = 0
        self._store, self._pid = None, None
        self.fetched = 0  # images fetched and decoded in this process (not from the cache)

    def n(self, name: str) -> int:
        return len(self.keys[name]) if name in self.keys else 0

    def validate(self, input_size: int) -> None:
        if input_size != self.cfg.input_size:
            raise ValueError(
                f"input_size: the index was made for {self.cfg.input_size}, not {input_size}"
            )
        self.validate_labels()

    def worker_init(self, worker_id: int) -> None:
        """In each loader process: its share of the cache; its own blob store at the first fetch."""
        import torch

        self.cache_bytes //= max(1, torch.utils.data.get_worker_info().num_workers)

    def _blobs(self) -> BlobStore:
        if self._pid != os.getpid():
            self._store, self._pid = self.blob_store(), os.getpid()
        return self._store

    def images(self, name: str, idx: np.ndarray) -> np.ndarray:
        S = self.cfg.input_size
        out = np.empty((len(idx), S, S, 3), np.uint8)
        for k, i in enumerate(np.asarray(idx).tolist()):
            out[k] = self._image(name, i)
        return out

    def _image(self, name: str, i: int) -> np.ndarray:
        hit = self._cache.get((name, i))
        if hit is not None:
            self._cache.move_to_end((name, i))
            return hit
        try:
            img = read_image(self._blobs(), self.keys[name][i].decode())
            x = training_input(
                img, self.cfg, tuple(self.grasp_at[i]) if name == "grasp_patches" else None
            )
        except (
            Unreadable,
            OSError,
            ValueError,
        ) as e:  # gone or no longer decoding since the index was made
            # the index cannot lose it now (every batch is fixed ahead): a grey
            # image, said in the log
            log.warning(
                "record seq %s: its image %s cannot be read (%s); trained as grey",
                self.seqs[name][i],
                name,
                type(e).__name__,
            )
            x = np.full((self.cfg.input_size,) * 2 + (3,), 128, np.uint8)
        self.fetched += 1
        if x.nbytes <= self.cache_bytes:
            self._cache[(name, i)] = x
            self._cached += x.nbytes
            while self._cached > self.cache_bytes:
                _, old = self._cache.popitem(last=False)
                self._cached -= old.nbytes
        return x


class _Index:
    """Accumulates the index of the training split, page by page, as small numpy chunks."""

    def __init__(self):
        self.chunks: dict[str, list] = defaultdict(list)
        self.groups = 0

    def add_page(self, rows: list) -> None:
        cols: dict[str, list] = defaultdict(list)
        for row in rows:
            shas = [link.sha256.encode() for link in row.images]
            if row.kind == "grasp":
                cols["grasp_patches"].append(shas[0])
                cols["grasp_patches_seq"].append(row.seq)
                cols["grasp_at"].append((row.u, row.v))
                cols["grasp_bins"].append(row.angle_bin)
                cols["grasp_success"].append(bool(row.success))
            elif row.kind == "push":
                for name, sha in zip(("push_before", "push_after"), shas):
                    cols[name].append(sha)
                    cols[f"{name}_seq"].append(row.seq)
                cols["push_actions"].append(
                    (row.x_start, row.y_start, row.x_final, row.y_final, row.z_height)
                )
            elif row.kind == "poke":
                cols["poke_images"].append(shas[0])
                cols["poke_images_seq"].append(row.seq)
                cols["poke_targets"].append((row.poke_slope, row.poke_intercept))
            elif row.kind == "views":
                cols["identity_images"] += shas
                cols["identity_images_seq"] += [row.seq] * len(shas)
                cols["identity_groups"] += [self.groups] * len(shas)
                self.groups += 1
        types = {
            "grasp_at": np.float32,
            "grasp_bins": np.int64,
            "grasp_success": bool,
            "push_actions": np.float32,
            "poke_targets": np.float32,
            "identity_groups": np.int64,
        }
        for name, values in cols.items():
            dtype = types.get(name, np.int64 if name.endswith("_seq") else "S64")
            self.chunks[name].append(np.array(values, dtype))

    def build(self) -> dict[str, np.ndarray]:
        return {name: np.concatenate(parts) for name, parts in self.chunks.items()}


def stream_training_data(
    session: Session,
    job_id: str,
    cfg: TrainConfig,
    blob_store: Callable[[], BlobStore],
    skipped: list | None = None,
    *,
    page: int = 1000,
    cache_bytes: int = 256 << 20,
) -> tuple[StreamingData, TrainingData]:
    """(train, validation) from the job's snapshot in canonical order, read `page` records at a
    time: the training split as a StreamingData, the validation split (one object in ten, at most
    VALIDATION_MAX records a kind) in memory. Records whose derived values cannot train are left
    out and noted in `skipped`."""
    skipped = [] if skipped is None else skipped
    store = blob_store()
    index, val = _Index(), _Builder(cfg, store)
    val_kinds: dict[str, int] = defaultdict(int)
    for rows in _pages(session, snapshot_order(session, job_id)[0], page):
        usable = []
        for row in rows:
            if is_validation(row.object_id):
                if val_kinds[row.kind] < VALIDATION_MAX:
                    val_kinds[row.kind] += 1
                    add_or_skip(val, row, skipped)
            elif (reason := unusable(row)) is not None:
                skipped.append({"id": row.id, "kind": row.kind, "reason": reason})
            elif (note := _unreadable(store, row)) is not None:
                # an image gone or no longer decoding: skipped here, like the arrays path, not
                # trained as grey later
                skipped.append(note)
            else:
                usable.append(row)
        index.add_page(usable)
    return StreamingData(cfg, blob_store, index.build(), cache_bytes), val.build()


def _unreadable(store: BlobStore, row: Interaction) -> dict | None:
    """A skip note when one of the record's images cannot be read back (read once here, so that
    the job names the record rather than train on a grey image)."""
    for link in row.images:
        try:
            read_image(store, link.sha256)
        except Unreadable as e:
            return skip_note(row.id, row.kind, e)
    return None


def load_eval_data(
    session: Session, blobs: BlobStore, cfg: TrainConfig, skipped: list | None = None
) -> EvalData | None:
    """The held-out objects' views (meta.split == "eval"), each labelled by object and category;
    its `fingerprint` names the records. Records whose images cannot be read are left out, noted
    in `skipped`."""
    rows = session.scalars(
        select(Interaction).where(
            Interaction.kind == "views", Interaction.meta["split"].as_string() == "eval"
        )
    ).all()
    notes: list[dict] = []
    ev = eval_data(rows, blobs, cfg, notes)
    if skipped is not None:
        skipped += notes
    left_out = {note["id"] for note in notes}
    rows = [r for r in rows if r.id not in left_out]
    if ev is not None:
        ev.fingerprint = fingerprint(
            np.array([r.id.encode() for r in rows], "S"),
            np.array([r.content_hash.encode() for r in rows], "S64"),
        )
    return ev


def eval_data(rows, blobs, cfg: TrainConfig, skipped: list | None = None) -> EvalData | None:
    """Views records as a retrieval set: every image labelled by its object and category (None: no
    rows). A record one of whose images cannot be read is left out whole, noted in `skipped`."""
    prepared = {}  # each record's images as network inputs
    for row in rows:
        try:
            prepared[row.id] = [
                training_input(read_image(blobs, link.sha256), cfg) for link in row.images
            ]
        except Unreadable as e:
            if skipped is not None:
                skipped.append(skip_note(row.id, row.kind, e))
    rows = [row for row in rows if row.id in prepared]
    if not rows:
        return None
    images, objects, categories, views = [], [], [], []
    object_index: dict[str, int] = {}
    category_index: dict[str, int] = {}
    per_object: dict[int, int] = defaultdict(int)
    for row in canonical(
        rows
    ):  # object numbers, and so the bootstrap's draws, do not follow arrival
        obj = object_index.setdefault(row.object_id or row.id, len(object_index))
        cat = category_index.setdefault(
            str(row.meta.get("category", "unknown")), len(category_index)
        )
        for img in prepared[row.id]:
            images.append(img)
            objects.append(obj)
            categories.append(cat)
            views.append(per_object[obj])
            per_object[obj] += 1
    return EvalData(
        images=np.stack(images),
        object_ids=np.array(objects),
        categories=np.array(categories),
        views=np.array(views),
    )
