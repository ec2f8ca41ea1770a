"""Identity views (paper 3.4): several images of one object from one interaction.

Training: the robot looks at the object on the table from a few viewpoints, then, after a
successful grasp, lifts it in front of a side camera and turns it, taking a view at each stop (the
paper's "around 5 images ... in every successful grasp"). Without the looks, every positive pair
shows the gripper, and an identity-only embedding learned that rather than the object (measured:
held-out instance recall@1 0.25 against 0.60 for the random-init root).
Evaluation: a held-out object lies on the table and the camera circles it at several elevations, the
lighting changing between views, so that retrieval has to match shape rather than pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot.sim.camera import Lighting, View
from robot.sim.grasp import grasp
from robot.sim.objects import ObjectSpec
from robot.sim.world import World

HOLD_AT = (0.0, 0.0, 0.30)
CAMERA_DISTANCE = 0.24


@dataclass
class ViewsResult:
    images: list[np.ndarray]
    attempts: int  # grasps tried before one held


class NotHeld(Exception):
    """No grasp held the object, or it slipped out while being turned."""


def eval_views(world: World, spec: ObjectSpec, rng: np.random.Generator, n_views: int = 10) -> list[np.ndarray]:
    """A held-out object on the table, seen from `n_views` viewpoints around it."""
    return table_views(world, spec, rng, n_views)


def held_views(world: World, spec: ObjectSpec, rng: np.random.Generator, n_views: int = 5,
               max_attempts: int = 4, n_table: int = 3) -> ViewsResult:
    """`n_table` looks at the object on the table, then a grasp and `n_views` views of it turned
    in the gripper: one interaction's views, all of them identity positives."""
    looks = table_views(world, spec, rng, n_table) if n_table else []
    for attempt in range(1, max_attempts + 1):
        g = grasp(world, spec, rng, theta_std_around_narrowest=10.0, offset_std=0.006, render=False,
                  lift_speed=0.5)
        if not g.success:
            continue
        grip, obj, c = g.gripper, g.obj, world.client
        grip.move(world, HOLD_AT, speed=0.8, settle=10)
        images = []
        azimuth = rng.uniform(0, 2 * math.pi)  # where the camera stands, fixed for the episode
        for k in range(n_views):
            if k:
                grip.move(world, HOLD_AT, yaw=grip.yaw + 2 * math.pi / n_views, spin_speed=12.0, settle=6)
            if not all(grip.touching(obj.body)):
                break
            lo, hi = obj.aabb(c)
            elevation = math.radians(rng.uniform(-10, 30))
            images.append(world.render(View.orbit(tuple((lo + hi) / 2), CAMERA_DISTANCE, azimuth, elevation)))
        if len(images) == n_views:
            return ViewsResult(looks + images, attempt)
    raise NotHeld(f"{spec.object_id}: no grasp held it in {max_attempts} attempts")


def table_views(world: World, spec: ObjectSpec, rng: np.random.Generator, n_views: int) -> list[np.ndarray]:
    """The object on the table, seen from `n_views` viewpoints around it (the robot looking before
    it grasps; for held-out objects, the evaluation views)."""
    world.reset(rng)
    obj = world.spawn(spec)
    lo, hi = obj.aabb(world.client)
    target = tuple((lo + hi) / 2)
    images = []
    for k in range(n_views):
        world.light = Lighting.sample(rng)
        azimuth = 2 * math.pi * k / n_views + rng.uniform(-0.2, 0.2)
        elevation = math.radians(rng.uniform(25, 75))
        images.append(world.render(View.orbit(target, rng.uniform(0.26, 0.36), azimuth, elevation)))
    return images
