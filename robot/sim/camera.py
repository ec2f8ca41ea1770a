"""Cameras and images: PyBullet's CPU renderer (ER_TINY_RENDERER), per-episode
lighting, sensor noise, PNG.

Top-down cameras look straight down with image +u along robot +x and image +v along robot -y (an
ordinary, non-mirrored view from above), so an angle measured counterclockwise from +x in the robot
frame is measured counterclockwise from +u as the image is seen on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import cv2
import numpy as np
import pybullet as p


def rgb(values) -> tuple[float, float, float]:
    """Three numbers (an RGB colour, a white balance) as floats."""
    r, g, b = (float(v) for v in values)
    return r, g, b


# How the light's colour is drawn (SimConfig.light): "mild", each channel 0.85-1 and a white
# balance of 0.9-1.1 (a white lamp); "kelvin", a black body of 3,000-7,000 K (warm bulb to
# daylight) and a white balance of 0.85-1.15, so that two looks at an object differ in light
# colour as two rooms or two cameras do. The transfer set's views go further (2,500-9,000 K).
Light = Literal["mild", "kelvin"]
LIGHTS: tuple[str, ...] = get_args(Light)


def kelvin_rgb(k: float) -> np.ndarray:
    """The colour of a black body at k kelvin, 0..1 (Tanner Helland's fit),
    normalised to its maximum."""
    t = k / 100
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = (
        99.4708025861 * math.log(t) - 161.1195681661
        if t <= 66
        else 288.1221695283 * (t - 60) ** -0.0755148492
    )
    b = (
        255.0
        if t >= 66
        else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    )
    c = np.clip([r, g, b], 1, 255)
    return c / c.max()


@dataclass(frozen=True)
class Lighting:
    """What changes between episodes so that objects are not recognised by their
    pixels' colour alone."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float]
    ambient: float
    diffuse: float
    specular: float
    shadow: bool
    gain: float  # exposure
    tint: tuple[float, float, float]  # white balance
    noise: float  # sensor noise, grey levels (std)

    @staticmethod
    def sample(rng: np.random.Generator, light: Light = "mild") -> Lighting:
        az, el = rng.uniform(0, 2 * math.pi), rng.uniform(0.35, 1.4)
        if light == "kelvin":
            color, balance = kelvin_rgb(rng.uniform(3000, 7000)), (0.85, 1.15)
        else:
            color, balance = rng.uniform(0.85, 1.0, 3), (0.9, 1.1)
        return Lighting(
            direction=(math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)),
            color=rgb(color),
            ambient=float(rng.uniform(0.35, 0.65)),
            diffuse=float(rng.uniform(0.35, 0.7)),
            specular=float(rng.uniform(0.0, 0.3)),
            shadow=bool(rng.random() < 0.5),
            gain=float(rng.uniform(0.8, 1.2)),
            tint=rgb(rng.uniform(*balance, 3)),
            noise=float(rng.uniform(0.5, 3.0)),
        )


@dataclass(frozen=True)
class View:
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float

    @staticmethod
    def top_down(x: float, y: float, span: float, height: float = 0.5) -> View:
        """Looks down on (x, y) from `height` metres; the image spans `span`
        metres at table level."""
        fov = math.degrees(2 * math.atan(span / 2 / height))
        return View((x, y, height), (x, y, 0.0), (0.0, 1.0, 0.0), fov)

    @staticmethod
    def orbit(
        target: tuple[float, float, float],
        distance: float,
        azimuth: float,
        elevation: float,
        fov_deg: float = 35.0,
    ) -> View:
        """Looks at `target` from `distance` metres, azimuth and elevation in radians."""
        ce = math.cos(elevation)
        eye = (
            target[0] + distance * ce * math.cos(azimuth),
            target[1] + distance * ce * math.sin(azimuth),
            target[2] + distance * math.sin(elevation),
        )
        return View(eye, target, (0.0, 0.0, 1.0), fov_deg)


class Camera:
    def __init__(self, client: int, width: int = 224, height: int = 224):
        self.client, self.width, self.height = client, width, height

    def render(
        self, view: View, light: Lighting, rng: np.random.Generator, segmentation: bool = False
    ):
        """An RGB uint8 image (H x W x 3) with the lighting's exposure, white balance and noise;
        with `segmentation`, (image, the body id each pixel shows (H x W int, -1 for none)): what a
        robot's object detection gives, from the same render."""
        vm = p.computeViewMatrix(view.eye, view.target, view.up, physicsClientId=self.client)
        pm = p.computeProjectionMatrixFOV(
            view.fov_deg, self.width / self.height, 0.05, 3.0, physicsClientId=self.client
        )
        _, _, rgba, _, seg = p.getCameraImage(
            self.width,
            self.height,
            vm,
            pm,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=light.direction,
            lightColor=light.color,
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=int(light.shadow),
            flags=0 if segmentation else p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgb = (
            np.asarray(rgba, dtype=np.uint8)
            .reshape(self.height, self.width, 4)[:, :, :3]
            .astype(np.float32)
        )
        rgb *= np.asarray(light.tint, dtype=np.float32) * light.gain
        rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(light.noise)
        image = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        if segmentation:
            return image, np.asarray(seg, dtype=np.int64).reshape(self.height, self.width)
        return image


def _top_down(view: View) -> None:
    if view.up != (0.0, 1.0, 0.0) or view.eye[:2] != view.target[:2]:
        raise ValueError(
            "a top-down view (View.top_down) is needed: image +u along +x, +v along -y"
        )


def pixel_to_table(
    view: View, width: int, height: int, u: float, v: float, z: float = 0.0
) -> tuple[float, float]:
    """The point (x, y) at height `z` that pixel (u, v) of a top-down view shows: the pinhole model
    PyBullet renders with (`fov_deg` vertical, aspect width / height). (u, v) as grasp records
    give them: (width / 2, height / 2) is the optical axis, the view's (x, y). At z > 0 (an
    object's top) a pixel off the axis is nearer the axis than at table level: parallax."""
    _top_down(view)
    half_h = (view.eye[2] - z) * math.tan(math.radians(view.fov_deg) / 2)
    half_w = half_h * width / height
    return (
        view.eye[0] + (u - width / 2) / (width / 2) * half_w,
        view.eye[1] - (v - height / 2) / (height / 2) * half_h,
    )


def table_to_pixel(
    view: View, width: int, height: int, x: float, y: float, z: float = 0.0
) -> tuple[float, float]:
    """The inverse of pixel_to_table: where the point (x, y, z) appears in the top-down view."""
    _top_down(view)
    half_h = (view.eye[2] - z) * math.tan(math.radians(view.fov_deg) / 2)
    half_w = half_h * width / height
    return (
        width / 2 + (x - view.eye[0]) / half_w * (width / 2),
        height / 2 - (y - view.eye[1]) / half_h * (height / 2),
    )


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
