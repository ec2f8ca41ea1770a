"""Image preprocessing shared by training (workers) and inference (the API): numpy + cv2 only.

Training and serving must see pixels the same way, so resize, crop and normalize live here once
(decoding lives once too, in service/interactions/images.py: `decode`). Images are RGB uint8
HxWx3 everywhere; network input is float32 NCHW, normalized with the constants below (they
travel in the ONNX metadata too). No torch import: the API process imports this module.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

# ImageNet channel statistics (RGB, on 0..1 pixels): a fixed, documented normalization.
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
ANGLE_BINS = 18  # grasp angles in 10-degree bins over [0, 180)


def resize(img: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Resize to size (square int, or (width, height)); area filter when shrinking."""
    w, h = (size, size) if isinstance(size, int) else size
    if img.shape[1] == w and img.shape[0] == h:
        return img
    shrink = w < img.shape[1] or h < img.shape[0]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def crop_patch(
    img: np.ndarray, u: float, v: float, patch_px: int, out_size: int | None = None
) -> np.ndarray:
    """Square patch of patch_px pixels centred on (u, v) (column, row), edge-replicated past
    borders, resized to out_size. Centre convention: pixel (u, v) lands at index (patch_px - 1) / 2,
    the same convention as the dense grasp map's offset (export.py)."""
    x0 = math.floor(u - (patch_px - 1) / 2 + 0.5)
    y0 = math.floor(v - (patch_px - 1) / 2 + 0.5)
    pad = max(0, -x0, -y0, x0 + patch_px - img.shape[1], y0 + patch_px - img.shape[0])
    if pad:
        img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        x0, y0 = x0 + pad, y0 + pad
    patch = img[y0 : y0 + patch_px, x0 : x0 + patch_px]
    return resize(patch, out_size) if out_size else np.ascontiguousarray(patch)


def angle_bin(theta_deg: float) -> int:
    """docs/design.md: bin = round(theta / 10) mod 18, halves rounded up (5 deg -> bin 1; Python's
    round would send 5 to 0 and 15 to 2)."""
    return math.floor(theta_deg / 10.0 + 0.5) % ANGLE_BINS


def normalize(images: np.ndarray) -> np.ndarray:
    """uint8 HxWx3 or NxHxWx3 RGB -> float32 (N)x3xHxW, (x/255 - MEAN) / STD."""
    x = np.asarray(images)
    single = x.ndim == 3
    if single:
        x = x[None]
    scale = (1.0 / (255.0 * np.asarray(STD, np.float32))).reshape(1, 1, 1, 3)
    shift = (np.asarray(MEAN, np.float32) / np.asarray(STD, np.float32)).reshape(1, 1, 1, 3)
    out = (x.astype(np.float32) * scale - shift).transpose(0, 3, 1, 2)
    out = np.ascontiguousarray(out)
    return out[0] if single else out


def to_input(img: np.ndarray, size: int) -> np.ndarray:
    """A whole image (push, poke, views) -> the square network input, uint8 size x size x 3."""
    return resize(img, size)
