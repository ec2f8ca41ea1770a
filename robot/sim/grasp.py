"""Planar grasps (paper 3.1): a top-down grasp at (x, y, theta) near the object,
labelled by the physics.

The image is a top-down view centred on the grasp point, taken before the gripper moves in, so the
grasp point is the image centre (u, v) = (W / 2, H / 2). theta_deg is the direction along which the
jaws close, counterclockwise from robot +x (= from image +u as seen on screen), in [0, 180).
Success = the object is lifted clear of the table and both fingers still touch it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from curiosity.robot.sim.camera import View, pixel_to_table
from curiosity.robot.sim.gripper import FINGER_REACH, MAX_OPENING, Gripper
from curiosity.robot.sim.objects import ObjectSpec
from curiosity.robot.sim.world import Placed, World, narrowest_direction

GRASP_SPAN = 0.24  # metres of table the grasp image covers
LIFT = 0.15
SUCCESS_CLEARANCE = 0.04  # the object's lowest point must be this high above the table


@dataclass
class GraspResult:
    image: np.ndarray | None
    u: float
    v: float
    theta_deg: float
    success: bool
    x: float
    y: float
    narrowest_deg: float  # of the object's footprint before the grasp: what the tests compare to
    obj: Placed
    gripper: Gripper


def object_centre(world: World, obj: Placed) -> np.ndarray:
    lo, hi = obj.aabb(world.client)
    return (lo + hi) / 2


def grasp(
    world: World,
    spec: ObjectSpec,
    rng: np.random.Generator,
    theta_deg: float | None = None,
    offset_std: float = 0.025,
    theta_std_around_narrowest: float | None = None,
    render: bool = True,
    lift_speed: float = 0.3,
    choose_theta: Callable[[np.ndarray], float] | None = None,
    choose_grasp: Callable[[np.ndarray, np.ndarray], tuple[float, float, float]] | None = None,
) -> GraspResult:
    """One grasp episode. Default: theta uniform, grasp point within a few centimetres of the
    object's centre (sd `offset_std` per axis, cut at 2.5 sd), as a robot aims at a detected blob:
    off-centre points that close on a chord or on nothing fail, which the grasp image shows.

    `theta_std_around_narrowest`: aim theta at the object's narrowest direction (with this spread in
    degrees) instead, as a robot does when it wants the object in hand, which needs no grasp image
    (`render=False`). `choose_theta(image)`: a policy (e.g. a trained grasp head) picks the angle
    from the grasp image, which is taken first.

    `choose_grasp(image, on_object)`: a policy picks the grasp itself, (u, v, theta_deg) in pixels
    of the image taken at the aimed point (`on_object`: H x W bool, the pixels that show the
    object, from the same render). The pixel is mapped to the table through the camera model
    (camera.pixel_to_table) at the height of the object's top, the surface that pixel shows, and
    the grasp runs there; the result's (u, v) are the chosen pixel. Every draw before the choice
    is the default's, so a policy's episode starts as the random sampler's does.
    """
    world.reset(rng)
    obj = world.spawn(spec)
    c = world.client
    centre = object_centre(world, obj)
    narrow = narrowest_direction(obj.world_points(c)[:, :2])
    x, y = centre[:2] + np.clip(rng.normal(0.0, offset_std, 2), -2.5 * offset_std, 2.5 * offset_std)
    if theta_deg is None and theta_std_around_narrowest is not None:
        theta_deg = narrow + rng.normal(0, theta_std_around_narrowest)
    elif theta_deg is None:
        theta_deg = rng.uniform(0.0, 180.0)
    view = View.top_down(float(x), float(y), GRASP_SPAN)
    h, w = world.camera.height, world.camera.width
    u, v = w / 2, h / 2
    if choose_grasp is not None:
        image, seg = world.render(view, segmentation=True)
        u, v, theta_deg = (float(a) for a in choose_grasp(image, seg == obj.body))
        x, y = pixel_to_table(view, w, h, u, v, z=float(obj.aabb(c)[1][2]))
    else:
        image = world.render(view) if render or choose_theta else None
    if choose_theta is not None:
        theta_deg = choose_theta(image)
    theta_deg = (
        round(float(theta_deg) % 180.0, 3) % 180.0
    )  # rounding 179.9996 gives 180: wrap again

    gripper = Gripper(c)
    top = float(obj.aabb(c)[1][2])
    tip = max(0.006, top - 0.045)  # deep enough to hold, never lower than just above the table
    palm_z = tip + FINGER_REACH
    yaw = math.radians(theta_deg)
    gripper.teleport([x, y, max(palm_z, top + FINGER_REACH) + 0.03], yaw)
    gripper.set_opening(MAX_OPENING, instant=True)
    gripper.move(world, [x, y, palm_z], speed=0.35)
    gripper.set_opening(0.0)
    _close(world, gripper)
    gripper.move(world, [x, y, palm_z + LIFT], speed=lift_speed, settle=20)
    lowest = float(obj.aabb(c)[0][2])
    success = lowest > SUCCESS_CLEARANCE and all(gripper.touching(obj.body))
    return GraspResult(
        image, u, v, theta_deg, bool(success), float(x), float(y), narrow, obj, gripper
    )


def _close(world: World, gripper: Gripper, min_steps: int = 30, max_steps: int = 80) -> None:
    """Steps until the jaws stop closing (on the object or on each other), then
    lets the grip build up."""
    world.step(min_steps - 10)
    last = gripper.opening()
    for _ in range(min_steps - 10, max_steps - 10, 10):
        world.step(10)
        now = gripper.opening()
        if last - now < 5e-4:
            break
        last = now
    world.step(10)
