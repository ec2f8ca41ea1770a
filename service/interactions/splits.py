"""Which split a stored record belongs to, in one place: `eval` for the held-out objects (a robot
marks them, meta.split = "eval"; never training data), `validation` for one training object in
VALIDATION_SHARE by a hash of its id (the heads' validation figures), `train` for the rest."""

import zlib

SPLITS = ("train", "validation", "eval")
VALIDATION_SHARE = 10  # one object in ten is held out of training for the heads' validation metrics


def is_validation(object_id: str | None) -> bool:
    return object_id is not None and zlib.crc32(object_id.encode()) % VALIDATION_SHARE == 0


def split_of(meta: dict | None, object_id: str | None) -> str:
    if (meta or {}).get("split") == "eval":
        return "eval"
    return "validation" if is_validation(object_id) else "train"
