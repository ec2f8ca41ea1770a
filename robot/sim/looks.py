"""What things look like: procedural textures for objects and tables, made here (no downloads).

An object's look is a pure function of its id and is tied to its material, as in the real world
(wood shows grain, cardboard is brown with fine flutes, foam is speckled, rubber is dark and matte,
plastic is a plain saturated colour): a poke's stiffness is something the camera can see. Within
a material, colours, pattern scale and orientation vary per object, so the look tells the material
but not the instance, and colour alone is shared by many objects.

A table's look is drawn per view (`table_style`): one of many textures (wood, tiles, cloth, noise,
plain) in a random colour. Views of one object on different tables then share nothing but the
object, which is what retrieval must match; a thumbnail or a random-init network, which mostly
sees the table, cannot.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

TEXTURE_PX = 128
TABLE_STYLES = 48  # distinct table textures per process (each is also tinted per view)

# Base colours shared by many objects, so that colour alone does not tell objects apart.
PALETTE = (
    (0.80, 0.15, 0.12),
    (0.15, 0.55, 0.20),
    (0.15, 0.30, 0.75),
    (0.90, 0.80, 0.15),
    (0.90, 0.45, 0.10),
    (0.50, 0.20, 0.60),
    (0.85, 0.85, 0.80),
    (0.45, 0.32, 0.20),
)


@dataclass(frozen=True)
class Look:
    pattern: str  # plain, grain, flutes, speckle, matte
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    scale: float  # stripes per texture width
    angle_deg: float
    seed: int


def _grid(px: int = TEXTURE_PX) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:px, 0:px].astype(np.float32) / px
    return x, y


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    return np.asarray(a, np.float32) * (1 - t[..., None]) + np.asarray(b, np.float32) * t[..., None]


def render_look(look: Look) -> np.ndarray:
    """The texture (RGB float 0..1, TEXTURE_PX square) of an object's look."""
    rng = np.random.default_rng(look.seed)
    x, y = _grid()
    a = np.radians(look.angle_deg)
    s = x * np.cos(a) + y * np.sin(a)
    if look.pattern == "plain":
        t = np.zeros_like(x)
    elif look.pattern == "grain":  # wood: wavy bands
        warp = 0.08 * np.sin(2 * np.pi * (x * np.sin(a) - y * np.cos(a)) * 2 + rng.uniform(0, 6))
        t = 0.5 + 0.5 * np.sin(2 * np.pi * look.scale * (s + warp))
    elif look.pattern == "flutes":  # cardboard: fine regular stripes
        t = (np.sin(2 * np.pi * look.scale * 2 * s) > 0.3).astype(np.float32) * 0.6
    elif look.pattern == "speckle":  # foam: blotches
        t = (rng.random((16, 16)) > 0.55).astype(np.float32)
        t = cv2.resize(t, (TEXTURE_PX, TEXTURE_PX), interpolation=cv2.INTER_NEAREST)
    elif look.pattern == "matte":  # rubber: big soft dots
        cx, cy = (x * look.scale) % 1 - 0.5, (y * look.scale) % 1 - 0.5
        t = ((cx**2 + cy**2) < 0.09).astype(np.float32)
    else:
        raise ValueError(f"unknown pattern {look.pattern!r}")
    return np.clip(_mix(look.color, look.color2, t), 0, 1)


def table_texture(index: int) -> np.ndarray:
    """The index-th table texture (RGB float 0..1, near white so the per-view
    tint sets its colour)."""
    rng = np.random.default_rng([7, index])
    x, y = _grid(512)
    kind = index % 6
    a = rng.uniform(0, np.pi)
    s = x * np.cos(a) + y * np.sin(a)
    if kind == 0:  # plain
        t = np.zeros_like(x)
    elif kind == 1:  # wood planks
        t = 0.5 + 0.5 * np.sin(
            2 * np.pi * rng.uniform(18, 60) * (s + 0.02 * np.sin(2 * np.pi * 5 * x))
        )
    elif kind == 2:  # tiles
        n = rng.integers(12, 36)
        t = (((x * n) % 1 < 0.06) | ((y * n) % 1 < 0.06)).astype(np.float32)
    elif kind == 3:  # checks (cloth)
        n = rng.integers(18, 60)
        t = ((np.floor(x * n) + np.floor(y * n)) % 2).astype(np.float32) * 0.6
    elif kind == 4:  # noise (stone)
        k = int(rng.integers(24, 120))
        t = cv2.resize(
            rng.random((k, k)).astype(np.float32), (512, 512), interpolation=cv2.INTER_CUBIC
        )
    else:  # stripes
        t = (np.sin(2 * np.pi * rng.uniform(9, 36) * s) > 0).astype(np.float32) * 0.7
    dark = rng.uniform(0.35, 0.75)
    return np.clip(_mix((1.0, 1.0, 1.0), (dark, dark, dark), np.clip(t, 0, 1)), 0, 1)


@lru_cache(maxsize=None)
def _texture_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="curiosity-sim-textures-"))


def texture_file(name: str, make) -> str:
    """Makes (`make()`: RGB float 0..1) and writes a texture once per process (pybullet loads
    textures from files; every episode's resetSimulation forgets them, the file stays)."""
    path = _texture_dir() / f"{name}.png"
    if not path.exists():
        tmp = path.with_suffix(".tmp.png")
        cv2.imwrite(str(tmp), (make()[:, :, ::-1] * 255).round().astype(np.uint8))
        tmp.replace(path)
    return str(path)


class Textures:
    """Textures loaded into one PyBullet client; `resetSimulation` forgets them,
    so `clear` after it."""

    def __init__(self, client: int):
        self.client = client
        self.loaded: dict[str, int] = {}

    def clear(self) -> None:
        self.loaded.clear()

    def get(self, name: str, make) -> int:
        if name not in self.loaded:
            self.loaded[name] = p.loadTexture(texture_file(name, make), physicsClientId=self.client)
        return self.loaded[name]

    def table(self, index: int) -> int:
        return self.get(f"table-{index}", lambda: table_texture(index))

    def look(self, object_id: str, look: Look) -> int:
        return self.get(f"object-{object_id}", lambda: render_look(look))


def table_style(rng: np.random.Generator) -> tuple[int, tuple[float, float, float, float]]:
    """(texture index, RGBA tint) of a table for one view."""
    hue = rng.uniform(0, 180)
    hsv = np.array([[[hue, rng.uniform(20, 160), rng.uniform(110, 235)]]], np.uint8)
    r, g, b = map(float, cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0)
    return int(rng.integers(TABLE_STYLES)), (r, g, b, 1.0)
