"""The in-memory data interface between the record store and training/evaluation (no DB here).

The caller (the Celery job) turns a dataset snapshot into these arrays with service/preprocess.py:
grasp patches with `crop_patch(img, u, v, cfg.grasp_patch_px, cfg.input_size)`, whole
images with `to_input(img, cfg.input_size)`, angle bins with `angle_bin(theta_deg)`.
Every image array is RGB uint8 (N, S, S, 3) with S = cfg.input_size.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields

import cv2
import numpy as np
import torch

from curiosity.service import preprocess
from curiosity.workers.network import BIN_DEG, turn

IMAGE_FIELDS = ("grasp_patches", "push_before", "push_after", "poke_images", "identity_images")
# training patches a distillation step (curiosity.workers.train.distil_loss): their 72 turned and
# mirrored views each (144) are the student's batch, and the teacher's 72 passes a patch its cost
DISTIL_PATCHES = 2


class Examples(ABC):
    """What a Sampler draws from: the labels as small arrays in memory (grasp_bins, grasp_success,
    push_actions, poke_targets, identity_groups; None where a task has no data) and the images by
    index (`images(name, idx)`, RGB uint8 (len(idx), S, S, 3), name one of IMAGE_FIELDS or
    "ae_images"). `TrainingData` holds the images as arrays;
    `curiosity.workers.data.store.StreamingData` fetches and decodes them from the blob store as
    they are asked for, so memory stays flat however large the snapshot."""

    grasp_bins = grasp_success = push_actions = poke_targets = identity_groups = None
    ae_images = None

    @abstractmethod
    def n(self, name: str) -> int:
        """How many images `name` holds."""

    @abstractmethod
    def images(self, name: str, idx: np.ndarray) -> np.ndarray:
        """The images of `name` at `idx`."""

    def ae_parts(self) -> list[tuple[str, int]]:
        """The auto-encoder's pool as (field, size) parts: ae_images when
        given, else every image."""
        if self.n("ae_images"):
            return [("ae_images", self.n("ae_images"))]
        return [(name, self.n(name)) for name in IMAGE_FIELDS if self.n(name)]

    def counts(self) -> dict[str, int]:
        """Usable examples per task (identity: images in groups of two or more)."""
        ident = 0
        if self.identity_groups is not None and len(self.identity_groups):
            _, inverse, sizes = np.unique(
                self.identity_groups, return_inverse=True, return_counts=True
            )
            ident = int((sizes[inverse] >= 2).sum()) if len(sizes) >= 2 else 0
        return {
            "grasp": self.n("grasp_patches"),
            "push": self.n("push_before"),
            "poke": self.n("poke_images"),
            "identity": ident,
            "autoencoder": sum(n for _, n in self.ae_parts()),
        }

    def validate_labels(self) -> None:
        """Labels are finite and in range; raises ValueError naming the field."""
        for name in ("push_actions", "poke_targets"):
            a = getattr(self, name)
            if a is not None and not np.isfinite(a).all():
                raise ValueError(f"{name}: non-finite values")
        if (
            self.grasp_bins is not None
            and len(self.grasp_bins)
            and not (
                (self.grasp_bins >= 0).all() and (self.grasp_bins < preprocess.ANGLE_BINS).all()
            )
        ):
            raise ValueError("grasp_bins: outside [0, 18)")


@dataclass
class TrainingData(Examples):
    """Examples held in memory as arrays: tests, benchmarks, experiments and
    the validation split."""

    grasp_patches: np.ndarray | None = None  # (N, S, S, 3) uint8, centred on the grasp point
    grasp_bins: np.ndarray | None = None  # (N,) int, executed angle's bin in [0, 18)
    grasp_success: np.ndarray | None = None  # (N,) bool / 0-1
    # (N,) int: the object of each grasp (intervals resample objects)
    grasp_objects: np.ndarray | None = None
    push_before: np.ndarray | None = None  # (N, S, S, 3) uint8
    push_after: np.ndarray | None = None  # (N, S, S, 3) uint8
    push_actions: np.ndarray | None = None  # (N, 5) x_start, y_start, x_final, y_final, z_height
    poke_images: np.ndarray | None = None  # (N, S, S, 3) uint8
    poke_targets: np.ndarray | None = None  # (N, 2) slope, intercept of the tactile line fit
    identity_images: np.ndarray | None = None  # (M, S, S, 3) uint8: views and push before/after
    identity_groups: np.ndarray | None = None  # (M,) int: same value = same interaction (positives)
    # (K, S, S, 3) auto-encoder baseline; None: all images above
    ae_images: np.ndarray | None = None

    def n(self, name: str) -> int:
        a = getattr(self, name)
        return 0 if a is None else len(a)

    def images(self, name: str, idx: np.ndarray) -> np.ndarray:
        return getattr(self, name)[idx]

    def all_images(self) -> np.ndarray:
        parts = [
            a
            for a in (
                self.grasp_patches,
                self.push_before,
                self.push_after,
                self.poke_images,
                self.identity_images,
            )
            if a is not None and len(a)
        ]
        return np.concatenate(parts) if parts else np.zeros((0, 1, 1, 3), np.uint8)

    def validate(self, input_size: int) -> None:
        """Shapes and dtypes agree; raises ValueError naming the field."""
        if self.grasp_objects is not None and self.n("grasp_patches") != len(self.grasp_objects):
            raise ValueError("grasp_objects: must have one object a grasp patch")
        pairs = {
            "grasp_patches": ("grasp_bins", "grasp_success"),
            "push_before": ("push_after", "push_actions"),
            "poke_images": ("poke_targets",),
            "identity_images": ("identity_groups",),
        }
        for f in fields(self):
            a = getattr(self, f.name)
            if a is None:
                continue
            if a.ndim == 4 and (a.dtype != np.uint8 or a.shape[1:] != (input_size, input_size, 3)):
                raise ValueError(
                    f"{f.name}: want uint8 (N, {input_size}, {input_size}, 3), got "
                    f"{a.dtype} {a.shape}"
                )
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"{f.name}: non-finite values")
        for main, rest in pairs.items():
            a = getattr(self, main)
            for r in rest:
                b = getattr(self, r)
                if (a is None) != (b is None) or (a is not None and len(a) != len(b)):
                    raise ValueError(f"{r}: must be given with {main} and have the same length")
        self.validate_labels()


@dataclass
class EvalData:
    """Held-out objects. Retrieval queries are images with view == query_view,
    the gallery the rest."""

    images: np.ndarray  # (N, S, S, 3) uint8
    object_ids: np.ndarray  # (N,) int instance label
    categories: np.ndarray  # (N,) int category label
    views: np.ndarray  # (N,) int view index within the object's images
    tasks: TrainingData | None = None  # held-out grasps / pushes / pokes for head metrics
    query_view: int = 0
    # of the stored records it was made from (curiosity.workers.data.store.fingerprint)
    fingerprint: str | None = None


# N/mm, under the softest material's (foam, ~1.2): a noisy fit's floor before the log
MIN_POKE_SLOPE = 0.01


def poke_target(lines: np.ndarray, how: str) -> np.ndarray:
    """What the poke head regresses, from stored poke lines (N, 2) of (slope, intercept): the lines
    themselves ("line", the paper's target), or the log of the slope alone ("log_slope"). The slope
    is what the material sets, over a 50x range from foam to wood, so its log spaces the materials
    evenly; the intercept is where contact was first read, noise no image can predict (its spread
    is the same for every material), which a head can only memorise (docs/design.md, "Training")."""
    if how == "line":
        return lines
    return np.log(np.maximum(lines[:, :1], MIN_POKE_SLOPE)).astype(lines.dtype)


def target_stats(data: TrainingData, poke: str = "line") -> dict:
    """Per-dimension mean/std of push and poke targets (std 1 where constant; the poke target is
    `poke_target(lines, poke)`), and the training grasps' success rate (the grasp head's decision
    threshold, curiosity.workers.evaluate.grasp_metrics): stored with the model."""
    stats = {}
    if data.grasp_success is not None and len(data.grasp_success):
        stats["grasp_success_rate"] = float(np.mean(data.grasp_success))
    pokes = None if data.poke_targets is None else poke_target(np.asarray(data.poke_targets), poke)
    for name, arr in (("push", data.push_actions), ("poke", pokes)):
        if arr is not None and len(arr):
            std = arr.std(0)
            stats[f"{name}_mean"] = arr.mean(0).astype(float).tolist()
            stats[f"{name}_std"] = np.where(std > 1e-8, std, 1.0).astype(float).tolist()
    return stats


def standardise(arr: np.ndarray, stats: dict, name: str) -> np.ndarray:
    return ((arr - np.asarray(stats[f"{name}_mean"])) / np.asarray(stats[f"{name}_std"])).astype(
        np.float32
    )


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 NHWC -> normalised float NCHW through the shared preprocessing module."""
    return torch.from_numpy(preprocess.normalize(images))


def shift_colour(
    image: np.ndarray, turn: float, saturation: float, brightness: float
) -> np.ndarray:
    """An RGB uint8 image with its hue turned by `turn` (OpenCV's units: 180 a full turn), its
    saturation and brightness (HSV's value) multiplied."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + turn) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * brightness, 0, 255)
    return cv2.cvtColor(hsv.round().astype(np.uint8), cv2.COLOR_HSV2RGB)


def augment(
    images: np.ndarray,
    rng: np.random.Generator,
    min_scale: float = 0.75,
    colour: float = 0.0,
    grey: float = 0.0,
    blur: float = 0.0,
) -> np.ndarray:
    """Label-preserving changes for tasks whose label is the object itself (identity, poke): a
    random crop of at least `min_scale` of each side resized back, a horizontal flip, and a small
    change of brightness and contrast. `colour` (TrainConfig.colour_jitter, 0-1) also turns each
    image's hue by up to `colour` of a half turn either way and scales its saturation by 1 -/+
    colour / 2: at 0 colour is kept as part of what an object looks like; above it, the two views of
    an identity pair differ in colour as they do under another light, so colour alone stops telling
    objects. `grey` (TrainConfig.grayscale, 0-1) is the chance that an image is turned grey (its
    luma in all three channels): a pair of a colour view and a grey one is matched only by what
    both keep. `blur` (TrainConfig.blur, 0-1) is the chance that an image is blurred by a Gaussian
    of sigma 0.1-2.0 px at 224 px wide, scaled to the image (SimCLR's range): texture and edges
    then differ between the views, as they do at another distance or focus."""
    n, h, w, _ = images.shape
    out = np.empty_like(images)
    for i in range(n):
        s = rng.uniform(min_scale, 1.0)
        ch, cw = max(8, int(h * s)), max(8, int(w * s))
        y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = (
            preprocess.resize(images[i, y : y + ch, x : x + cw], (w, h)) if s < 1.0 else images[i]
        )
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        gain, bias = rng.uniform(0.8, 1.2), rng.uniform(-20, 20)
        if colour > 0:  # drawn only then: a config without it samples what it always did
            crop = shift_colour(
                np.ascontiguousarray(crop),
                rng.uniform(-90, 90) * colour,
                rng.uniform(1 - colour / 2, 1 + colour / 2),
                1.0,
            )
        if grey > 0 and rng.random() < grey:  # drawn only then, as the colour jitter
            crop = cv2.cvtColor(
                cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB
            )
        if blur > 0 and rng.random() < blur:  # drawn only then, as the colour jitter
            sigma = rng.uniform(0.1, 2.0) * w / 224
            crop = cv2.GaussianBlur(np.ascontiguousarray(crop), (0, 0), sigma)
        out[i] = np.clip(crop.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8)
    return out


def _turned_patch(img: np.ndarray, deg: int, mirror: bool) -> np.ndarray:
    """One patch turned counterclockwise by `deg` about its centre (quarter turns exact, others
    bilinear with the corners reflected), then mirrored left to right if `mirror`."""
    if deg % 90 == 0:
        img = np.rot90(img, deg // 90)
    else:
        h, w = img.shape[:2]
        m = cv2.getRotationMatrix2D(
            ((w - 1) / 2, (h - 1) / 2), deg, 1.0
        )  # positive: counterclockwise
        img = cv2.warpAffine(
            img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
        )
    return img[:, ::-1] if mirror else img


def turn_grasps(
    patches: np.ndarray, bins: np.ndarray, rng: np.random.Generator, step_deg: int = 90
) -> tuple[np.ndarray, np.ndarray]:
    """Grasp patches turned by a random multiple of `step_deg` and mirrored half the time, with the
    angle label turned with them (the patch is centred on the grasp point, so the point stays):
    turning counterclockwise on screen by d degrees adds d / 10 bins, a mirror image maps theta to
    180 - theta. Quarter turns are exact; other steps rotate about the patch centre and fill the
    corners by reflection. A step of 10 (one bin) lets every grasp teach every angle bin."""
    out, new = np.empty_like(patches), bins.copy()
    per_bin = 180 // preprocess.ANGLE_BINS
    for k in range(len(patches)):
        deg, mirror = int(rng.integers(360 // step_deg)) * step_deg, bool(rng.random() < 0.5)
        b = (bins[k] + deg // per_bin) % preprocess.ANGLE_BINS
        out[k], new[k] = (
            _turned_patch(patches[k], deg, mirror),
            (-b) % preprocess.ANGLE_BINS if mirror else b,
        )
    return out, new


def turn_to_bin0(
    x: torch.Tensor, bins: np.ndarray, rng: np.random.Generator | None = None
) -> torch.Tensor:
    """Grasp patches (B, 3, S, S) for a turned head (TrainConfig.grasp_angles): each turned so that
    its jaws lie along bin 0, as the network turns an image to ask about an angle
    (curiosity.workers.network.turn); with `rng` (augmentation) also half-turned and mirrored at
    random, which both keep bin 0."""
    deg = -BIN_DEG * bins
    if rng is not None:
        deg = deg + 180.0 * rng.integers(2, size=len(bins))
    x = turn(x, torch.from_numpy(deg.astype(np.float32)))
    if rng is not None:
        flip = torch.from_numpy(rng.random(len(bins)) < 0.5)
        x[flip] = x[flip].flip(3)
    return x


class Sampler:
    """Each task's batches as a pure function of (seed, stage, task, step, rank), so that a resumed
    run, and batches made ahead by loader processes, are exactly those of an uninterrupted run
    without any sampler state in the checkpoint.

    Which examples: every task walks through its examples in a fresh permutation each epoch,
    drawn from (seed, stage, task, epoch). Step k of a stage takes the positions
    [k * G, (k + 1) * G) of that walk, G = batch_size * world, and rank r the r-th slice of
    batch_size of them: N ranks of batch B see exactly the examples of one rank of batch N * B.
    Identity walks through its groups (each position is one positive pair from one views record).
    Everything else random in a batch (which two views of a group, negative pairs, augmentation)
    comes from a generator seeded by (seed, stage, task, step, rank).
    `augment_tasks`: tasks whose images are augmented (curiosity.workers.data.arrays.augment), with
    `colour_jitter`, `grayscale` and `blur` on whole images (identity, poke, autoencoder; grasp
    patches are turned)."""

    def __init__(
        self,
        data: Examples,
        stats: dict,
        batch_size: int,
        seed: int,
        augment_tasks: tuple[str, ...] = (),
        contrastive: bool = False,
        grasp_turn_deg: int = 90,
        grasp_turned: bool = False,
        poke: str = "line",
        rank: int = 0,
        world: int = 1,
        colour_jitter: float = 0.0,
        grayscale: float = 0.0,
        colour_pairs: str = "both",
        blur: float = 0.0,
    ):
        from curiosity.service.jobs.presets import TASKS

        self.d, self.stats, self.bs, self.seed = data, stats, batch_size, seed
        self.augment_tasks, self.contrastive = tuple(augment_tasks), contrastive
        self.grasp_turn_deg, self.grasp_turned, self.poke = grasp_turn_deg, grasp_turned, poke
        self.rank, self.world, self.colour_jitter = rank, world, colour_jitter
        self.grayscale, self.colour_pairs, self.blur = grayscale, colour_pairs, blur
        self.task_no = {t: i for i, t in enumerate(TASKS)}
        self._perms: dict = {}  # (what, stage) -> (epoch, permutation): the walk's current epoch
        parts = data.ae_parts()
        self.ae_names = [name for name, _ in parts]
        self.ae_ends = np.cumsum([n for _, n in parts]) if parts else np.zeros(0, np.int64)
        self.group_order = np.zeros(0, np.int64)
        if data.identity_groups is not None and len(data.identity_groups):
            groups = np.asarray(data.identity_groups)
            order = np.argsort(groups, kind="stable")
            _, starts, sizes = np.unique(groups[order], return_index=True, return_counts=True)
            keep = sizes >= 2  # a group of one view has no positive pair
            # compact: three int arrays, however many groups
            self.group_order, self.group_starts, self.group_sizes = order, starts[keep], sizes[keep]
            self.group_of = groups

    # --- which examples -------------------------------------------------------------------------

    def _perm(self, what: str, n: int, stage: int, epoch: int) -> np.ndarray:
        cached = self._perms.get((what, stage))
        if cached is None or cached[0] != epoch:
            key = [self.seed, stage, self.task_no.get(what, len(self.task_no)), epoch]
            cached = (epoch, np.random.default_rng(key).permutation(n))
            self._perms[(what, stage)] = cached
        return cached[1]

    def walk(self, what: str, n: int, stage: int, step: int, per_rank: int) -> np.ndarray:
        """This rank's `per_rank` examples of step `step`: indices into [0, n)."""
        start = step * per_rank * self.world + self.rank * per_rank
        epochs, offsets = np.divmod(np.arange(start, start + per_rank), n)
        out = np.empty(per_rank, np.int64)
        for e in np.unique(epochs):
            m = epochs == e
            out[m] = self._perm(what, n, stage, int(e))[offsets[m]]
        return out

    def rng(self, task: str, stage: int, step: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, stage, self.task_no[task], step, self.rank])

    # --- batches --------------------------------------------------------------------------------

    def batch(self, task: str, stage: int = 2, step: int = 0) -> dict[str, torch.Tensor]:
        d, bs, rng = self.d, self.bs, self.rng("grasp" if task == "distill" else task, stage, step)
        # the teacher's training patches, for its student (curiosity.workers.train.distil_loss)
        if task == "distill":
            i = self.walk("grasp", d.n("grasp_patches"), stage, step, DISTIL_PATCHES)
            return {"plain": to_tensor(d.images("grasp_patches", i))}
        if task == "grasp":
            i = self.walk(task, d.n("grasp_patches"), stage, step, bs)
            patches, bins = d.images("grasp_patches", i), d.grasp_bins[i].astype(np.int64)
            if self.grasp_turned:
                augment = rng if task in self.augment_tasks else None
                x, bins = turn_to_bin0(to_tensor(patches), bins, augment), np.zeros_like(bins)
            else:
                if task in self.augment_tasks:
                    patches, bins = turn_grasps(patches, bins, rng, self.grasp_turn_deg)
                x = to_tensor(patches)
            return {
                "x": x,
                "bin": torch.from_numpy(bins),
                "success": torch.from_numpy(np.asarray(d.grasp_success)[i].astype(np.int64)),
            }
        if task == "push":
            i = self.walk(task, d.n("push_before"), stage, step, bs)
            return {
                "x": to_tensor(d.images("push_before", i)),
                "x2": to_tensor(d.images("push_after", i)),
                "y": torch.from_numpy(standardise(d.push_actions[i], self.stats, "push")),
            }
        if task == "poke":
            i = self.walk(task, d.n("poke_images"), stage, step, bs)
            return {
                "x": to_tensor(self._maybe_augment(task, d.images("poke_images", i), rng)),
                "y": torch.from_numpy(
                    standardise(poke_target(d.poke_targets[i], self.poke), self.stats, "poke")
                ),
            }
        if task == "identity":
            # the contrastive variant takes every other pair of its batch as
            # negatives: all positives here
            a, b, y = self.identity_pairs(
                bs, 1.0 if self.contrastive else 0.5, stage=stage, step=step, rng=rng
            )
            # colour_pairs "one": the first view keeps its colour, so a pair is a view as the
            # camera saw it and one whose colour turned
            first = 0.0 if self.colour_pairs == "one" else self.colour_jitter
            return {
                "x": to_tensor(
                    self._maybe_augment(task, d.images("identity_images", a), rng, first)
                ),
                "x2": to_tensor(self._maybe_augment(task, d.images("identity_images", b), rng)),
                "y": torch.from_numpy(y),
            }
        if task == "autoencoder":
            i = self.walk(task, int(self.ae_ends[-1]), stage, step, bs)
            part = np.searchsorted(self.ae_ends, i, side="right")
            local = i - np.concatenate([[0], self.ae_ends])[part]
            images = np.empty((bs, *self._shape()), np.uint8)
            for k in np.unique(part):
                m = part == k
                images[m] = d.images(self.ae_names[k], local[m])
            return {"x": to_tensor(self._maybe_augment(task, images, rng))}
        raise ValueError(f"tasks: unknown task {task!r}")

    def _shape(self) -> tuple[int, ...]:
        return self.d.images(self.ae_names[0], np.zeros(1, np.int64)).shape[1:]

    def _maybe_augment(
        self, task: str, images: np.ndarray, rng: np.random.Generator, colour: float | None = None
    ) -> np.ndarray:
        """`images` augmented if `task` is, with `colour` (default: colour_jitter)."""
        colour = self.colour_jitter if colour is None else colour
        return (
            augment(images, rng, colour=colour, grey=self.grayscale, blur=self.blur)
            if task in self.augment_tasks
            else images
        )

    def identity_pairs(
        self,
        n: int,
        positive_share: float = 0.5,
        *,
        stage: int = 2,
        step: int = 0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positives (two images of one interaction, its group from the walk), then negatives
        (images of different interactions); half and half by default (the paper's pairs)."""
        rng = rng or self.rng("identity", stage, step)
        n_pos = int(round(n * positive_share))
        g = (
            self.walk("identity", len(self.group_starts), stage, step, n_pos)
            if n_pos
            else np.zeros(0, np.int64)
        )
        sizes, starts = self.group_sizes[g], self.group_starts[g]
        first = rng.integers(0, sizes) if n_pos else np.zeros(0, np.int64)
        second = (
            (first + 1 + rng.integers(0, sizes - 1)) % sizes if n_pos else first
        )  # another member
        a, b = self.group_order[starts + first], self.group_order[starts + second]
        m = len(self.group_of)
        na, nb = rng.integers(0, m, size=n - n_pos), rng.integers(0, m, size=n - n_pos)
        same = self.group_of[na] == self.group_of[nb]
        while same.any():  # redraw collisions; groups are many, so this ends quickly
            nb[same] = rng.integers(0, m, size=int(same.sum()))
            same = self.group_of[na] == self.group_of[nb]
        y = np.concatenate([np.ones(n_pos), -np.ones(n - n_pos)]).astype(np.float32)
        return np.concatenate([a, na]).astype(np.int64), np.concatenate([b, nb]).astype(np.int64), y
