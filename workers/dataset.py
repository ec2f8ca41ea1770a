"""From a job's dataset snapshot (the database and blob store) to the arrays training takes.

Grasp patches are cropped around (u, v) with the executed angle's bin as the label; push actions
and poke lines are the regression targets (standardised later, in training); identity positives
are the views of one interaction (a push's before and after are not: the same camera, light and
table a few pixels apart teach near-duplicate matching, not retrieval). Objects are split by a hash
of their id into train and validation; the eval split (held-out objects) is never training data.

`training_data` and `eval_data` take any rows with the Interaction fields and a `get(sha)` for
image bytes, so an experiment can build the very same arrays without a database
(bench/representation.py)."""

import zlib
from collections import defaultdict

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service import preprocess
from service.interactions.images import decode
from service.jobs.presets import TrainConfig
from service.storage.blobs import BlobStore
from service.storage.tables import Interaction, JobRecord
from workers.data import EvalData, TrainingData
from workers.usable import add_or_skip

VALIDATION_SHARE = 10  # one object in ten is held out of training for the heads' validation metrics


def is_validation(object_id: str | None) -> bool:
    return object_id is not None and zlib.crc32(object_id.encode()) % VALIDATION_SHARE == 0


def _stack(images: list[np.ndarray]) -> np.ndarray | None:
    return np.stack(images) if images else None


class _Builder:
    """Accumulates one split's arrays."""

    def __init__(self, cfg: TrainConfig, blobs: BlobStore):
        self.cfg, self.blobs, self.size = cfg, blobs, cfg.input_size
        self.lists: dict[str, list] = defaultdict(list)
        self.groups = 0

    def image(self, sha: str) -> np.ndarray:
        return decode(self.blobs.get(sha), stored=True)

    def add(self, row: Interaction) -> None:
        L, S, shas = self.lists, self.size, [link.sha256 for link in row.images]
        if row.kind == "grasp":
            L["grasp_patches"].append(preprocess.crop_patch(self.image(shas[0]), row.u, row.v, self.cfg.grasp_patch_px, S))
            L["grasp_bins"].append(row.angle_bin)
            L["grasp_success"].append(bool(row.success))
        elif row.kind == "push":
            before, after = (preprocess.to_input(self.image(s), S) for s in shas)
            L["push_before"].append(before)
            L["push_after"].append(after)
            L["push_actions"].append([row.x_start, row.y_start, row.x_final, row.y_final, row.z_height])
        elif row.kind == "poke":
            L["poke_images"].append(preprocess.to_input(self.image(shas[0]), S))
            L["poke_targets"].append([row.poke_slope, row.poke_intercept])
        elif row.kind == "views":
            L["identity_images"] += [preprocess.to_input(self.image(s), S) for s in shas]
            L["identity_groups"] += [self.groups] * len(shas)
            self.groups += 1

    def build(self) -> TrainingData:
        L = self.lists
        arrays = {}
        for name in ("grasp_patches", "push_before", "push_after", "poke_images", "identity_images"):
            arrays[name] = _stack(L[name])
        arrays["grasp_bins"] = np.array(L["grasp_bins"], np.int64) if L["grasp_bins"] else None
        arrays["grasp_success"] = np.array(L["grasp_success"], bool) if L["grasp_success"] else None
        arrays["push_actions"] = np.array(L["push_actions"], np.float32) if L["push_actions"] else None
        arrays["poke_targets"] = np.array(L["poke_targets"], np.float32) if L["poke_targets"] else None
        arrays["identity_groups"] = np.array(L["identity_groups"], np.int64) if L["identity_groups"] else None
        # the auto-encoder baseline sees every stored image once
        arrays["ae_images"] = _stack(L["grasp_patches"] + L["push_before"] + L["push_after"] + L["poke_images"]
                                     + L["identity_images"])
        return TrainingData(**arrays)


def training_data(rows, blobs, cfg: TrainConfig, skipped: list | None = None) -> tuple[TrainingData, TrainingData]:
    """(train, validation) from training records, split by object; records that cannot train are
    left out and noted in `skipped` (workers/usable.py)."""
    train, val = _Builder(cfg, blobs), _Builder(cfg, blobs)
    for row in rows:
        # issue 11: an unusable record is skipped and reported, never fatal
        add_or_skip(val if is_validation(row.object_id) else train, row, [] if skipped is None else skipped)
    return train.build(), val.build()


def load_training_data(session: Session, blobs: BlobStore, job_id: str, cfg: TrainConfig,
                       skipped: list | None = None) -> tuple[TrainingData, TrainingData]:
    """(train, validation) from the records the job's snapshot holds."""
    rows = session.scalars(
        select(Interaction).join(JobRecord, JobRecord.interaction_seq == Interaction.seq)
        .where(JobRecord.job_id == job_id).order_by(Interaction.seq)
    )
    return training_data(rows, blobs, cfg, skipped)


def load_eval_data(session: Session, blobs: BlobStore, cfg: TrainConfig) -> EvalData | None:
    """The held-out objects' views (meta.split == "eval"), each labelled by object and category."""
    rows = session.scalars(
        select(Interaction).where(Interaction.kind == "views", Interaction.meta["split"].as_string() == "eval")
        .order_by(Interaction.seq)
    ).all()
    return eval_data(rows, blobs, cfg)


def eval_data(rows, blobs, cfg: TrainConfig) -> EvalData | None:
    """Views records as a retrieval set: every image labelled by its object and category (None: no rows)."""
    if not rows:
        return None
    images, objects, categories, views = [], [], [], []
    object_index: dict[str, int] = {}
    category_index: dict[str, int] = {}
    per_object: dict[int, int] = defaultdict(int)
    for row in rows:
        obj = object_index.setdefault(row.object_id or row.id, len(object_index))
        cat = category_index.setdefault(str(row.meta.get("category", "unknown")), len(category_index))
        for link in row.images:
            images.append(preprocess.to_input(decode(blobs.get(link.sha256), stored=True), cfg.input_size))
            objects.append(obj)
            categories.append(cat)
            views.append(per_object[obj])
            per_object[obj] += 1
    return EvalData(images=np.stack(images), object_ids=np.array(objects), categories=np.array(categories),
                    views=np.array(views))
