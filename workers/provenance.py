"""What a trained model is a function of, stored with it (docs/design.md, "Reproducibility").

Training is a pure function of its recipe: the dataset (its fingerprint: the snapshot's record
ids and content hashes), the config (the seed in it), the torch thread count, and the code and
libraries that compute it on this kind of CPU. `recipe` hashes exactly those, so two models of
one recipe must have the same weights (`weights_sha256`); the registry flags them when they do
not (curiosity.service.models.registry.reproducibility). ONNX Runtime's version is recorded too: it
does not change the weights, only how the exported files are verified and served."""

import hashlib
import json

import cv2
import numpy as np
import onnxruntime
import torch

from curiosity.service.jobs.presets import TrainConfig
from curiosity.service.version import __version__


def environment() -> dict:
    """The code and libraries that compute a model here, and the CPU's kernel family (oneDNN picks
    its kernels, and so the order of float sums, by the instructions the CPU has)."""
    return {
        "code_version": __version__,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "cpu": torch.backends.cpu.get_cpu_capability(),
    }


def provenance(
    cfg: TrainConfig,
    dataset_fingerprint: str,
    records: int,
    weights_sha256: str,
    init_from: dict | None = None,
) -> dict:
    """The model row's provenance: its inputs, its recipe (their hash) and its weights' hash. `cfg`
    as trained (curiosity.workers.train.TrainResult.config: its threads those the run used).
    `init_from`: the model a fine-tuning job started from ({"model_id", "weights_sha256"}), an
    input like the others: the same recipe from other weights is another recipe."""
    env = environment()
    config = cfg.to_dict()
    recipe = {
        "dataset_fingerprint": dataset_fingerprint,
        "config": config,
        **{k: v for k, v in env.items() if k != "onnxruntime"},
    }
    if init_from is not None:
        recipe["init_from_model"] = init_from
    return {
        "dataset_fingerprint": dataset_fingerprint,
        "records": records,
        "seed": cfg.seed,
        "threads": cfg.threads,
        "workers": cfg.workers,
        **env,
        **({"init_from_model": init_from} if init_from is not None else {}),
        "config_sha256": _sha256(config),
        "recipe": _sha256(recipe),
        "weights_sha256": weights_sha256,
    }


def _sha256(value) -> str:
    return hashlib.sha256(
        json.dumps(value, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()
