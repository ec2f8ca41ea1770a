"""The object catalogue: every object the simulated robot can meet, its
category, material and split.

Two sources:
- pybullet_data's `random_urdfs` (ids `urdf-000` .. `urdf-999`, category `random_urdf`): irregular
  multi-part shapes sized for a jaw of a few centimetres; they have no categories, only instances.
  One of them, urdf-168 (training split), makes PyBullet's solver diverge on every drop: the
  collector's episodes then take another object (curiosity.robot.sim.world.World.spawn).
- procedural families (ids `<family>-000` .. `<family>-199`): boxes, bars (elongated boxes),
  cylinders, spheres, L and T shapes and mugs, built from primitives; the family is the category.

Everything about an object (shape, size, material, look, split) is a pure function of its id, so
every process and every run agrees on it. The look follows the material (curiosity.robot.sim.looks),
so what a poke feels is visible; sizes are drawn so that many objects fit the 6 cm jaw only across
their narrow side (a grasp's angle matters) and some not at all (a robot's first
attempts mostly fail).

The split is fixed by the id alone: an object is held out for evaluation when the first 8 hex digits
of sha256(object_id) are 0 modulo 10 (about 10% of each family). Training episodes only ever draw
`train_objects()`; `eval_objects()` are only rendered as `views` records with meta split "eval".
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pybullet_data

from curiosity.robot.sim.looks import PALETTE, Look
from curiosity.robot.sim.materials import MATERIALS, Material

N_RANDOM_URDFS = 1000
FAMILY_SIZE = 200
FAMILIES = ("box", "bar", "cylinder", "sphere", "lshape", "tshape", "mug")
URDF_CATEGORY = "random_urdf"
URDF_SCALE = 0.015  # the scale every random_urdfs file applies to its mesh


def digest(text: str) -> int:
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def split_of(object_id: str) -> str:
    return "eval" if digest(object_id) % 10 == 0 else "train"


@dataclass(frozen=True)
class Part:
    """A primitive in the object's frame. kind: box (dims = half extents), cylinder (radius,
    height), sphere (radius)."""

    kind: str
    dims: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0


@dataclass(frozen=True)
class ObjectSpec:
    object_id: str
    category: str
    material: Material
    color: tuple[float, float, float]
    look: Look
    mass: float
    urdf: str | None = None  # for random_urdfs
    parts: tuple[Part, ...] = field(default=())  # for procedural objects

    @property
    def split(self) -> str:
        return split_of(self.object_id)

    def local_points(self) -> np.ndarray:
        """Points on the object's outline in its own frame (N x 3): what its
        footprint is made of."""
        if self.urdf is not None:
            return _obj_vertices(self.urdf)
        return _parts_points(self.parts)


def _rng_for(object_id: str) -> np.random.Generator:
    return np.random.default_rng(digest("shape:" + object_id))


def _make_family(family: str, rng: np.random.Generator) -> tuple[Part, ...]:
    u = rng.uniform
    if family == "box":  # often wider than the jaw one way: the angle decides
        return (Part("box", (u(0.02, 0.06), u(0.012, 0.032), u(0.015, 0.03))),)
    if family == "bar":  # longer than the 6 cm jaw opens, mostly narrower than it
        return (Part("box", (u(0.05, 0.08), u(0.012, 0.03), u(0.012, 0.025))),)
    if family == "cylinder":  # round: the radius decides, not the angle
        return (Part("cylinder", (u(0.018, 0.055), u(0.04, 0.10))),)
    if family == "sphere":
        return (Part("sphere", (u(0.02, 0.06),)),)
    if family in ("lshape", "tshape"):
        h, w = u(0.012, 0.025), u(0.012, 0.02)
        a, b = u(0.045, 0.065), u(0.03, 0.05)  # half length of the bar, length of the stem
        bar = Part("box", (a, w, h))
        stem_x = (a - w) if family == "lshape" else 0.0
        stem = Part("box", (w, b / 2, h), (stem_x, w + b / 2, 0.0))
        return (bar, stem)
    if family == "mug":
        r, hh, wall = u(0.026, 0.034), u(0.035, 0.05), 0.005
        n = 12
        ring = tuple(
            Part(
                "box",
                (wall / 2, r * math.tan(math.pi / n) + 0.001, hh),
                (r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n), 0.0),
                2 * math.pi * i / n,
            )
            for i in range(n)
        )
        bottom = Part("cylinder", (r, 0.006), (0.0, 0.0, -hh + 0.003))
        handle = Part("box", (0.008, 0.005, hh * 0.6), (r + 0.012, 0.0, 0.0))
        return ring + (bottom, handle)
    raise ValueError(f"unknown family {family!r}")


@lru_cache(maxsize=None)
def get_object(object_id: str) -> ObjectSpec:
    family, _, num = object_id.rpartition("-")
    if not num.isdigit():
        raise KeyError(object_id)
    material = MATERIALS[digest("material:" + object_id) % len(MATERIALS)]
    look = _look(object_id, material)
    color = look.color
    if family == "urdf":
        i = int(num)
        if not 0 <= i < N_RANDOM_URDFS:
            raise KeyError(object_id)
        return ObjectSpec(
            object_id,
            URDF_CATEGORY,
            material,
            color,
            look,
            0.1,
            urdf=f"random_urdfs/{i:03d}/{i:03d}.urdf",
        )
    if family not in FAMILIES or not 0 <= int(num) < FAMILY_SIZE:
        raise KeyError(object_id)
    parts = _make_family(family, _rng_for(object_id))
    volume = sum(_volume(p) for p in parts)
    mass = float(np.clip(volume * 600.0, 0.03, 0.4))  # a light-wood density, bounded
    return ObjectSpec(object_id, family, material, color, look, mass, parts=parts)


# what each material looks like: pattern, where its colours come from, pattern scale
_MATERIAL_LOOKS = {
    "foam": ("speckle", range(8), (1, 1)),
    "rubber": ("matte", (2, 5, 7, 1), (3, 7)),
    "cardboard": ("flutes", (7, 4, 6), (6, 14)),
    "plastic": ("plain", range(8), (1, 1)),
    "wood": ("grain", (7, 4, 3), (2, 6)),
}


def _look(object_id: str, material: Material) -> Look:
    h = digest("look:" + object_id)
    rng = np.random.default_rng(h)
    pattern, colours, (lo, hi) = _MATERIAL_LOOKS[material.name]
    colours = tuple(colours)
    base = np.array(PALETTE[colours[h % len(colours)]]) + rng.normal(0.0, 0.04, 3)
    second = (
        base * rng.uniform(0.45, 0.7)
        if pattern != "speckle"
        else np.array(PALETTE[int(rng.integers(8))])
    )

    def clip(c) -> tuple[float, float, float]:
        r, g, b = (float(v) for v in np.clip(c, 0.02, 0.98))
        return r, g, b

    return Look(
        pattern, clip(base), clip(second), float(rng.uniform(lo, hi)), float(rng.uniform(0, 180)), h
    )


def all_object_ids() -> list[str]:
    ids = [f"urdf-{i:03d}" for i in range(N_RANDOM_URDFS)]
    ids += [f"{f}-{i:03d}" for f in FAMILIES for i in range(FAMILY_SIZE)]
    return ids


@lru_cache(maxsize=None)
def train_objects() -> tuple[str, ...]:
    return tuple(i for i in all_object_ids() if split_of(i) == "train")


@lru_cache(maxsize=None)
def eval_objects() -> tuple[str, ...]:
    """Held-out objects, interleaved by category so the first N cover every category."""
    by_cat: dict[str, list[str]] = {}
    for i in all_object_ids():
        if split_of(i) == "eval":
            by_cat.setdefault(get_object(i).category, []).append(i)
    out: list[str] = []
    cats = [c for c in (*FAMILIES, URDF_CATEGORY) if c in by_cat]
    for k in range(max(len(v) for v in by_cat.values())):
        out += [by_cat[c][k] for c in cats if k < len(by_cat[c])]
    return tuple(out)


def _volume(p: Part) -> float:
    if p.kind == "box":
        return 8 * p.dims[0] * p.dims[1] * p.dims[2]
    if p.kind == "cylinder":
        return math.pi * p.dims[0] ** 2 * p.dims[1]
    return 4 / 3 * math.pi * p.dims[0] ** 3


def _parts_points(parts: tuple[Part, ...]) -> np.ndarray:
    pts = []
    for p in parts:
        if p.kind == "box":
            hx, hy, hz = p.dims
            local = np.array(
                [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
            )
        else:
            r = p.dims[0]
            hz = p.dims[1] / 2 if p.kind == "cylinder" else r
            a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
            ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            local = np.concatenate([np.c_[ring, np.full(24, -hz)], np.c_[ring, np.full(24, hz)]])
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        pts.append(local @ rot.T + np.array(p.pos))
    return np.concatenate(pts)


@lru_cache(maxsize=256)
def _obj_vertices(urdf: str) -> np.ndarray:
    obj = Path(pybullet_data.getDataPath()) / urdf.replace(".urdf", ".obj")
    verts = [line.split()[1:4] for line in obj.read_text().splitlines() if line.startswith("v ")]
    return np.asarray(verts, dtype=float) * URDF_SCALE
