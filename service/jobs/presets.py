"""The training config, typed (`TrainConfig`), and its presets. A job config is a preset plus
overrides (`make_config`).

`paper` is the network and recipe of docs/design.md exactly (the paper's cosine embedding loss).
`cpu` keeps the layer sequence and where each head attaches; it changes input size, conv1 stride
and widths, trains identity with the contrastive variant on augmented pairs, and poke on its head
alone (`head_only`), the log of the slope its target. Its values were
chosen by measurement on 2 shared CPU cores, on validation objects (workers/README.md, "The presets
and why").

A config is stored as JSON (in the model row and in every checkpoint) by `to_dict`, a dict of its
fields, and read back by `from_dict`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, get_args

from curiosity.service.errors import InvalidInput
from curiosity.service.interactions.schema import KINDS

# The task vocabulary, here once. The paper's four tasks train the shared root; the auto-encoder
# is a baseline of the study. Which stored record kinds feed each task (the eval
# split never trains):
PaperTask = Literal["grasp", "push", "poke", "identity"]
Task = Literal[PaperTask, "autoencoder"]
PAPER_TASKS: tuple[str, ...] = get_args(PaperTask)
TASKS: tuple[str, ...] = get_args(Task)
TASK_KINDS = {
    "grasp": ("grasp",),
    "push": ("push",),
    "poke": ("poke",),
    "identity": ("views",),
    "autoencoder": KINDS,
}
AUGMENTABLE = ("grasp", "identity", "poke", "autoencoder")  # push actions are in the robot's frame
# stage-2 tasks with a head of their own (TrainConfig.head_only)
HeadOnlyTask = Literal["push", "poke"]
HEAD_ONLY_ABLE: tuple[str, ...] = get_args(HeadOnlyTask)
# fields that change how a trained model is asked, not what training does: a trained model may be
# asked either way (a benchmark re-asks saved models with `TrainConfig.replace`)
ASKING_FIELDS = ("grasp_symmetric",)
# how the grasp head answers for an angle (TrainConfig.grasp_angles)
GraspAngles = Literal["bins", "turned"]
GRASP_ANGLES: tuple[str, ...] = get_args(GraspAngles)
POKE_TARGETS = ("line", "log_slope")  # what the poke head regresses (TrainConfig.poke_target)
# which views of an identity pair get colour jitter (TrainConfig.colour_pairs)
ColourPairs = Literal["both", "one"]
COLOUR_PAIRS: tuple[str, ...] = get_args(ColourPairs)


MAX_WORKERS = 8  # ranks of one data-parallel job


@dataclass(frozen=True)
class JobField:
    """How a training job's body (POST /jobs/train, and each job of a study) may set a TrainConfig
    field: the JSON type it takes, its bounds and what it does. The job's schema is built from
    these (curiosity.service.jobs.lifecycle.TrainJobIn), so a field is made settable here, once.
    The bounds are a few times the paper's own (20K iterations a stage, batch 128), so that no
    request can hold a worker for days."""

    type: Any
    doc: str = ""
    bounds: dict = dataclasses.field(
        default_factory=dict
    )  # pydantic Field's ge, le, min_length, max_length


def settable(default: Any, type_: Any, doc: str = "", **bounds: Any) -> Any:
    """A TrainConfig field with its default that a job may set (JobField)."""
    return dataclasses.field(default=default, metadata={"job": JobField(type_, doc, bounds)})


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run's network, data and recipe: every field, its type and meaning, here once.

    The defaults are the `paper` preset. A field added later defaults to what training did before
    it existed (identity_loss, augment, grasp_angles, poke_target, head_only, ...), so that a config
    stored without it (`from_dict`) means what it meant then. Built checked: a bad value raises
    ValueError naming the field (`validate`); `replace` gives a changed copy,
    checked the same way."""

    # network
    # side of the network's input in pixels; valid convs: conv4 7x7, 2x2 map into fc6
    input_size: int = 227
    conv1_stride: int = 4
    width: float = 1.0  # multiplies every conv/fc width (96, 256, 384, 384, 256, 4096, heads)
    init_std: float | None = None  # None: Gaussian N(0, 2/fan_in); a float: N(0, std^2) everywhere
    identity_margin: float = 0.5  # of the cosine embedding loss
    identity_loss: str = (
        "cosine"  # the paper's cosine embedding loss; "contrastive": InfoNCE over the batch
    )
    identity_temperature: float = 0.1  # of the contrastive variant
    augment: tuple[
        str, ...
    ] = ()  # tasks whose images are augmented in training (curiosity.workers.data.arrays.augment)
    # a bins head's augmented patches turn by multiples of this (10: every angle bin)
    grasp_turn_deg: int = 90
    colour_jitter: float = settable(
        0.0,
        float,
        "Augmented whole images (identity, poke) also get their hue turned by up to this share of "
        "a half turn either way and their saturation scaled by 1 -/+ half of it (0: colour "
        "kept; 1: any hue)",
        ge=0.0,
        le=1.0,
    )
    colour_pairs: ColourPairs = settable(
        "both",
        ColourPairs,
        "Which views of an identity pair get colour_jitter: 'both', each by its own draw, or "
        "'one', the second alone (the first keeps its colour, as the camera saw it)",
    )
    grayscale: float = settable(
        0.0,
        float,
        "The share of augmented whole images (identity, poke) turned grey, each by its own draw: "
        "an identity pair then often matches a colour view to a grey one (0: colour always kept)",
        ge=0.0,
        le=1.0,
    )
    blur: float = settable(
        0.0,
        float,
        "The share of augmented whole images (identity, poke) blurred by a Gaussian of sigma "
        "0.1-2.0 px at 224 px wide, scaled to the image, each by its own draw (0: never)",
        ge=0.0,
        le=1.0,
    )
    # "bins": the paper's head, 18 classifiers, one per angle bin; "turned": one classifier for jaws
    # along the patch's horizontal, trained on patches turned that way, asked about an angle by
    # turning the input (docs/design.md, "Network")
    grasp_angles: str = settable(
        "bins",
        GraspAngles,
        "The grasp head: 'bins', the paper's 18 classifiers (a dense map in one pass), "
        "or 'turned', one classifier asked each angle by turning the image (learns the angle; 18 "
        "passes a map)",
    )
    # the grasp head asked as the mean over the parallel jaws' four symmetries (the patch, its half
    # turn, its two mirror images): 4x the grasp passes
    # (curiosity.workers.network.CuriousNet.grasp_at)
    grasp_symmetric: bool = settable(
        False,
        bool,
        "Ask the grasp head as the mean over the parallel jaws' four symmetries (the patch, its "
        "half turn, its two mirror images): 4x the passes a map; the cpu preset's is true",
    )
    # a turned head's dense map costs 18 passes (72 asked four ways): after stage 2 this many steps
    # distil it (the teacher, asked as above) into an 18-bin head on the frozen root's conv4 (the
    # student), which the export serves in one pass; the teacher stays in the checkpoint and in the
    # figures (curiosity.workers.train.distil_loss, docs/design.md "Serving"). 0: off; a bins
    # head is served as it is
    grasp_distill_steps: int = settable(
        0,
        int,
        "Steps that distil a turned grasp head into an 18-bin head after stage 2, the map then "
        "served in one pass (0: serve the turned head itself, 18 or 72 passes a map); the cpu "
        "preset's is 100",
        ge=0,
        le=100_000,
    )
    ae_size: int = 32  # auto-encoder baseline target: the image resized to ae_size^2
    # from a poke's fitted line (curiosity.workers.data.arrays.poke_target): "line", the paper's
    # slope and intercept; "log_slope", the log of the slope alone, what the material sets
    # (docs/design.md, "Training")
    poke_target: str = "line"
    # data
    grasp_patch_px: int = 227  # patch cropped around (u, v) in source pixels, resized to input_size
    # training
    # trained in this order each stage-2 cycle (TASKS)
    tasks: tuple[str, ...] = settable(
        PAPER_TASKS, list[Task], "", min_length=1, max_length=len(TASKS)
    )
    # tasks of `tasks` that train their own head on the root's features and send no gradient into
    # the root: the root learns from the others alone, exactly as if these were not tasks
    head_only: tuple[str, ...] = settable(
        (),
        list[HeadOnlyTask],
        "Tasks that train their own head and send no gradient into the shared root "
        "([] : every task trains the root, as in the paper; the cpu preset's is ['poke'])",
        max_length=len(HEAD_ONLY_ABLE),
    )
    batch_size: int = settable(128, int, "", ge=1, le=512)
    stage1_iters: int = settable(
        20_000, int, "", ge=0, le=100_000
    )  # grasp steps (stage 1 runs only when grasp is a task)
    stage2_cycles: int = settable(
        20_000, int, "", ge=0, le=100_000
    )  # cycles of one batch of each task
    lr: float = 1e-3  # RMSprop, every optimiser
    rmsprop_alpha: float = 0.9
    rmsprop_eps: float = 1e-6
    weight_decay: float = 5e-4
    checkpoint_every: int = settable(
        1000, int, "Steps between checkpoints", ge=1, le=100_000
    )  # and one at each stage's end
    seed: int = settable(0, int, "", ge=0, le=2**32 - 1)  # the network's init and the batch sampler
    threads: int = 0  # torch threads; 0: torch default
    workers: int = settable(
        1,
        int,
        "Data-parallel ranks, one worker process each; each takes batch_size, so the "
        "global batch is workers x batch_size",
        ge=1,
        le=MAX_WORKERS,
    )
    preset: str = ""  # the preset it was made from ("" when built by hand)

    def __post_init__(self) -> None:
        # lists (JSON, callers) become tuples, so that a config never changes once built
        for name in ("tasks", "augment", "head_only"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        validate(self)

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with `changes`, checked."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The stored form (model rows, checkpoints): a dict of every field, lists for tuples."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A stored config back; a field it lacks (stored before the field existed) takes its
        default. Raises ValueError naming an unknown or bad field."""
        unknown = next((k for k in data if k not in FIELDS), None)
        if unknown is not None:
            raise ValueError(f"{unknown}: unknown config field")
        return cls(**data)


FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig))
# what a training job's body may set, in TrainConfig's order (the rest come from the preset)
JOB_FIELDS: dict[str, JobField] = {
    f.name: f.metadata["job"] for f in dataclasses.fields(TrainConfig) if "job" in f.metadata
}


def validate(cfg: TrainConfig) -> None:
    """The checks every config passes when built; ValueError naming the field."""
    bad = [t for t in cfg.tasks if t not in TASKS]
    if bad or not cfg.tasks:
        raise ValueError(f"tasks: unknown or empty {bad or list(cfg.tasks)} (known: {list(TASKS)})")
    if cfg.identity_loss not in ("cosine", "contrastive"):
        raise ValueError(f"identity_loss: {cfg.identity_loss!r} is not one of cosine, contrastive")
    if not cfg.identity_temperature > 0:
        raise ValueError("identity_temperature: must be > 0")
    bad = [t for t in cfg.augment if t not in AUGMENTABLE]
    if bad:
        raise ValueError(
            f"augment: {bad} cannot be augmented (push actions are in the robot's frame); "
            "choose from grasp, identity, poke, autoencoder"
        )
    if cfg.colour_pairs not in COLOUR_PAIRS:
        raise ValueError(
            f"colour_pairs: {cfg.colour_pairs!r} is not one of {', '.join(COLOUR_PAIRS)}"
        )
    if cfg.grasp_angles not in GRASP_ANGLES:
        raise ValueError(
            f"grasp_angles: {cfg.grasp_angles!r} is not one of {', '.join(GRASP_ANGLES)}"
        )
    bad = [t for t in cfg.head_only if t not in HEAD_ONLY_ABLE]
    if bad:
        raise ValueError(
            f"head_only: {bad} cannot train their head alone; choose from "
            f"{', '.join(HEAD_ONLY_ABLE)}"
        )
    if cfg.poke_target not in POKE_TARGETS:
        raise ValueError(
            f"poke_target: {cfg.poke_target!r} is not one of {', '.join(POKE_TARGETS)}"
        )
    if int(cfg.grasp_turn_deg) not in (10, 20, 30, 60, 90, 180):
        raise ValueError(
            "grasp_turn_deg: must turn the label by whole 10-degree bins and divide 360: "
            "one of 10, 20, 30, 60, 90, 180"
        )
    for key in ("stage1_iters", "stage2_cycles", "grasp_distill_steps"):
        if int(getattr(cfg, key)) < 0:
            raise ValueError(f"{key}: must be >= 0")
    for key in ("batch_size", "input_size", "conv1_stride", "checkpoint_every"):
        if int(getattr(cfg, key)) < 1:
            raise ValueError(f"{key}: must be >= 1")
    if not cfg.width > 0:
        raise ValueError("width: must be > 0")
    if not 1 <= int(cfg.workers) <= MAX_WORKERS:
        raise ValueError(f"workers: must be in [1, {MAX_WORKERS}] (one worker process a rank)")


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(preset="paper"),
    "cpu": TrainConfig(
        preset="cpu",
        input_size=107,  # stride-2 conv1: conv4 5x5, 1x1 map into fc6; the smallest valid size
        conv1_stride=2,
        width=0.5,  # beat 0.25 with twice the steps at equal time (workers/README.md)
        # chosen on validation objects (workers/README.md, "The recipe"): InfoNCE with augmented
        # pairs learns in minutes what the paper's cosine embedding loss does not; grasp patches
        # turned and mirrored with their label: without it the grasp head memorises its few hundred
        # grasps, with it it does not (both are near chance on validation grasps at this budget)
        identity_loss="contrastive",
        augment=("identity", "grasp", "poke"),
        # one classifier for every angle, the input turned to it: the 18-bin head learnt no angle at
        # all here (bench/grasp_angles.py, 3 seeds, validation objects: angle AUC within objects
        # 0.495 with 10-degree turns against 0.572 turned, best angle 0.97x a
        # random one against 1.02x)
        grasp_angles="turned",
        # what a bins head trained from this preset turns by: every grasp teaches every bin
        grasp_turn_deg=10,
        # asked as the mean over the jaws' symmetries (3 seeds at the study preset, validation
        # objects: docs/benchmarks.md, "The grasp head asked four ways")
        grasp_symmetric=True,
        # the served map: the four-way turned head distilled into one pass (100x faster on a 640x480
        # image; agreement on held-out grasps, the best angle not kept: docs/benchmarks.md, "The
        # distilled grasp map")
        grasp_distill_steps=100,
        # poke trains its own head, on the log of the slope, and not the root: in this world its
        # gradient costs the representation (3 seeds, validation objects: R@1 0.667 without it
        # against 0.637 with it at the study preset, 0.588 against 0.514-0.532 at the demo's budget;
        # docs/benchmarks.md, "Poke trains its head only"); the intercept is noise
        # (curiosity.workers.data.arrays.poke_target)
        head_only=("poke",),
        poke_target="log_slope",
        ae_size=24,
        grasp_patch_px=107,
        batch_size=32,
        stage1_iters=250,
        stage2_cycles=125,  # one cycle = 4 task batches, 6 x 32 images
        lr=3e-4,
        weight_decay=0.0,
        checkpoint_every=100,
        threads=2,
    ),
}
# the figures' recipe: the cpu preset with 4x its steps, so that a variant trains within an hour: on
# 2 cores, 3,000 grasps, the preset's tasks train in 918 s, all four into the root in 857-907 s,
# identity only in 202-410 s (docs/benchmarks.md)
PRESETS["study"] = PRESETS["cpu"].replace(
    preset="study", stage1_iters=1000, stage2_cycles=500, checkpoint_every=250
)
# the cpu preset's recipe on the smallest network that is still the same network (1/16 widths, 57
# px at conv1 stride 1) for a few steps: every stage, the export and the served maps in seconds, to
# see a deployment's whole path work; what it learns is noise
PRESETS["tiny"] = PRESETS["cpu"].replace(
    preset="tiny",
    input_size=57,
    conv1_stride=1,
    width=1 / 16,
    batch_size=8,
    stage1_iters=20,
    stage2_cycles=10,
    grasp_distill_steps=10,
    checkpoint_every=10,
)


def distills(cfg: TrainConfig) -> bool:
    """Whether training ends by distilling the grasp head into a one-pass 18-bin
    head (the one served)."""
    return cfg.grasp_angles == "turned" and cfg.grasp_distill_steps > 0


def check_preset(preset: str) -> None:
    """InvalidInput (422) naming `preset` when it is not one of PRESETS."""
    if preset not in PRESETS:
        raise InvalidInput(
            f"preset: unknown preset {preset!r} (one of {', '.join(PRESETS)})", field="preset"
        )


def make_config(preset: str = "cpu", **overrides: Any) -> TrainConfig:
    """Preset plus overrides; None overrides mean 'use the preset'. Raises
    ValueError naming the field."""
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown preset {preset!r} (known: {sorted(PRESETS)})")
    changes = {}
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in FIELDS:
            raise ValueError(f"{key}: unknown config field")
        changes[key] = value
    return PRESETS[preset].replace(**changes)
