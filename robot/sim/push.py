"""Planar pushes (paper 3.2): image before, a push from X_start to X_final at a height, image after.

The push direction is drawn from a von Mises distribution around the direction from the object to
the workspace centre, so pushes bring objects back toward the middle rather than off the table. The
start point lies just outside the object's footprint on the far side, so the closed jaws hit it.
The five parameters are in metres in the robot frame; z_height is the fingertips' height above the
table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from curiosity.robot.sim.camera import View
from curiosity.robot.sim.gripper import FINGER_HALF, FINGER_REACH, Gripper
from curiosity.robot.sim.objects import ObjectSpec
from curiosity.robot.sim.world import World

PUSH_SPAN = 0.45  # the push camera sees the whole workspace
SPAWN_RADIUS = 0.15
KAPPA = 3.0


@dataclass
class PushResult:
    before: np.ndarray
    after: np.ndarray
    x_start: float
    y_start: float
    x_final: float
    y_final: float
    z_height: float
    moved: float  # how far the object's centre moved (m): for checks, not sent


def push(world: World, spec: ObjectSpec, rng: np.random.Generator) -> PushResult:
    world.reset(rng)
    r, a = SPAWN_RADIUS * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
    obj = world.spawn(spec, xy=(r * math.cos(a), r * math.sin(a)))
    c = world.client
    view = View.top_down(0.0, 0.0, PUSH_SPAN, height=0.6)
    before = world.render(view)

    lo, hi = obj.aabb(c)
    centre = (lo + hi) / 2
    towards = (
        math.atan2(-centre[1], -centre[0])
        if np.hypot(*centre[:2]) > 0.01
        else rng.uniform(-math.pi, math.pi)
    )
    phi = float(rng.vonmises(towards, KAPPA))
    d = np.array([math.cos(phi), math.sin(phi)])
    proj = (obj.world_points(c)[:, :2] - centre[:2]) @ d
    back = float(-proj.min()) + FINGER_HALF[1] + 0.01 + rng.uniform(0.0, 0.03)
    start = centre[:2] - d * back
    final = start + d * (back + rng.uniform(0.0, 0.08))
    z = float(rng.uniform(0.006, max(0.008, min(0.03, 0.7 * (hi[2] - 0.0)))))

    gripper = Gripper(c)
    gripper.set_opening(0.0, instant=True)
    yaw = phi + math.pi / 2  # the jaws' broad side faces the push
    palm = z + FINGER_REACH
    gripper.teleport([start[0], start[1], palm + 0.05], yaw)
    gripper.move(world, [start[0], start[1], palm], speed=0.4)
    gripper.move(world, [final[0], final[1], palm], speed=0.25)
    gripper.move(world, [final[0], final[1], palm + 0.08], speed=0.4)
    gripper.park()
    world.settle(obj, max_steps=120)
    after = world.render(view)
    lo1, hi1 = obj.aabb(c)
    moved = float(np.linalg.norm(((lo1 + hi1) / 2 - centre)[:2]))
    return PushResult(
        before, after, float(start[0]), float(start[1]), float(final[0]), float(final[1]), z, moved
    )
