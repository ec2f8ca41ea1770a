"""Model and training presets as data. A job config is a preset plus overrides (`make_config`).

`paper` is the network and recipe of docs/design.md exactly (the paper's cosine embedding loss).
`cpu` keeps the layer sequence and where each head attaches; it changes input size, conv1 stride
and widths, and trains identity with the contrastive variant on augmented pairs. Its values were
chosen by measurement on 2 shared CPU cores, on validation objects (workers/README.md, "The cpu
preset" and "What was tried").
"""

from __future__ import annotations

import copy
from typing import Any

from service.interactions.schema import KINDS

# The task vocabulary, here once. The paper's four tasks train the shared root; the auto-encoder
# is a baseline of the study. Which stored record kinds feed each task (the eval split never trains):
PAPER_TASKS = ("grasp", "push", "poke", "identity")
TASKS = (*PAPER_TASKS, "autoencoder")
TASK_KINDS = {"grasp": ("grasp",), "push": ("push",), "poke": ("poke",), "identity": ("views",),
              "autoencoder": KINDS}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        # network
        "input_size": 227,  # valid convs: conv4 7x7, 2x2 map into fc6
        "conv1_stride": 4,
        "width": 1.0,  # multiplies every conv/fc width (96, 256, 384, 384, 256, 4096, heads)
        "init_std": None,  # None: Gaussian N(0, 2/fan_in); a float: N(0, std^2) everywhere
        "identity_margin": 0.5,
        "identity_loss": "cosine",  # the paper's cosine embedding loss; "contrastive": InfoNCE over the batch
        "identity_temperature": 0.1,  # of the contrastive variant
        "augment": [],  # tasks whose images are augmented in training (workers.data.augment)
        "grasp_turn_deg": 90,  # augmented grasp patches turn by multiples of this (10: every angle bin)
        "ae_size": 32,  # auto-encoder baseline target: the image resized to ae_size^2
        # data
        "grasp_patch_px": 227,  # patch cropped around (u, v) in source pixels, resized to input_size
        # training
        "tasks": list(PAPER_TASKS),
        "batch_size": 128,
        "stage1_iters": 20_000,
        "stage2_cycles": 20_000,
        "lr": 1e-3,
        "rmsprop_alpha": 0.9,
        "rmsprop_eps": 1e-6,
        "weight_decay": 5e-4,
        "checkpoint_every": 1000,
        "seed": 0,
        "threads": 0,  # 0: torch default
    },
    "cpu": {
        "input_size": 107,  # stride-2 conv1: conv4 5x5, 1x1 map into fc6; the smallest valid size
        "conv1_stride": 2,
        "width": 0.5,  # beat 0.25 with twice the steps at equal time (workers/README.md)
        "init_std": None,
        "identity_margin": 0.5,
        # chosen on validation objects (workers/README.md, "What was tried"): InfoNCE with augmented
        # pairs learns in minutes what the paper's cosine embedding loss does not
        "identity_loss": "contrastive",
        "identity_temperature": 0.1,
        "augment": ["identity"],
        "grasp_turn_deg": 90,
        "ae_size": 24,
        "grasp_patch_px": 107,
        "tasks": list(PAPER_TASKS),
        "batch_size": 32,
        "stage1_iters": 250,
        "stage2_cycles": 125,  # one cycle = 4 task batches, 6 x 32 images
        "lr": 3e-4,
        "rmsprop_alpha": 0.9,
        "rmsprop_eps": 1e-6,
        "weight_decay": 0.0,
        "checkpoint_every": 100,
        "seed": 0,
        "threads": 2,
    },
}


def make_config(preset: str = "cpu", **overrides: Any) -> dict[str, Any]:
    """Preset plus overrides; None overrides mean 'use the preset'. Raises ValueError naming the field."""
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown preset {preset!r} (known: {sorted(PRESETS)})")
    cfg = copy.deepcopy(PRESETS[preset])
    cfg["preset"] = preset
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in cfg:
            raise ValueError(f"{key}: unknown config field")
        cfg[key] = value
    validate(cfg)
    return cfg


def validate(cfg: dict[str, Any]) -> None:
    bad = [t for t in cfg["tasks"] if t not in TASKS]
    if bad or not cfg["tasks"]:
        raise ValueError(f"tasks: unknown or empty {bad or cfg['tasks']} (known: {list(TASKS)})")
    if cfg["identity_loss"] not in ("cosine", "contrastive"):
        raise ValueError(f"identity_loss: {cfg['identity_loss']!r} is not one of cosine, contrastive")
    if not cfg["identity_temperature"] > 0:
        raise ValueError("identity_temperature: must be > 0")
    bad = [t for t in cfg.get("augment", []) if t not in ("grasp", "identity", "poke", "autoencoder")]
    if bad:
        raise ValueError(f"augment: {bad} cannot be augmented (push actions are in the robot's frame); "
                         "choose from grasp, identity, poke, autoencoder")
    if int(cfg["grasp_turn_deg"]) not in (10, 20, 30, 60, 90, 180):
        raise ValueError("grasp_turn_deg: must turn the label by whole 10-degree bins and divide 360: "
                         "one of 10, 20, 30, 60, 90, 180")
    for key in ("stage1_iters", "stage2_cycles"):
        if int(cfg[key]) < 0:
            raise ValueError(f"{key}: must be >= 0")
    for key in ("batch_size", "input_size", "conv1_stride", "checkpoint_every"):
        if int(cfg[key]) < 1:
            raise ValueError(f"{key}: must be >= 1")
    if not cfg["width"] > 0:
        raise ValueError("width: must be > 0")
