"""Identity views (paper 3.4): several images of one object from one interaction.

The robot looks at the object on the table, picks it up and puts it down elsewhere (simulated by
placing it anew, at another position and yaw), and looks again: between two looks the viewpoint,
the light, the table top (texture and colour) and the other objects on the table all change, so
that only the object recurs. Every image shows the object on a table from where a camera would
stand, never the gripper: the positives teach exactly what retrieval is asked (measured before: with
in-hand views the only shared cue was colour, and identity training fell below random weights).

Held-out objects are seen the same way (`eval_views`): same renderer, same variation, so a
representation is measured on what it was trained for, on objects it never saw.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from curiosity.robot.sim.camera import Lighting, View
from curiosity.robot.sim.objects import ObjectSpec, get_object, train_objects
from curiosity.robot.sim.world import SPAWN_TRIES, DropDiverged, Placed, World

MAX_DISTRACTORS = 2
DISTRACTOR_RING = (0.11, 0.17)  # metres from the object: at the edges of the frame, never on it
MOVE_EVERY = 2  # the robot moves the object after this many looks


def eval_views(
    world: World, spec: ObjectSpec, rng: np.random.Generator, n_views: int = 10
) -> list[np.ndarray]:
    """A held-out object on the table, seen `n_views` times."""
    return table_views(world, spec, rng, n_views)


def table_views(
    world: World, spec: ObjectSpec, rng: np.random.Generator, n_views: int
) -> list[np.ndarray]:
    """`n_views` looks at the object on the table; the object moves every MOVE_EVERY looks, the
    table top, light, distractors and viewpoint change at every look."""
    world.reset(rng)
    obj: Placed | None = None
    others: list[Placed] = []
    images: list[np.ndarray] = []
    for k in range(n_views):
        for other in others:
            p.removeBody(other.body, physicsClientId=world.client)
        if k % MOVE_EVERY == 0:
            if obj is not None:
                p.removeBody(obj.body, physicsClientId=world.client)
            obj = world.spawn(spec, xy=(rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)))
        assert obj is not None  # spawned at k = 0
        lo, hi = obj.aabb(world.client)
        target = (lo + hi) / 2
        azimuth = rng.uniform(0, 2 * math.pi)  # where the camera stands, seen from the object
        others = [
            _distractor(world, target, azimuth, rng)
            for _ in range(int(rng.integers(MAX_DISTRACTORS + 1)))
        ]
        world.restyle_table(rng)
        world.light = Lighting.sample(rng, world.light_kind)
        elevation = math.radians(rng.uniform(25, 75))
        images.append(
            world.render(View.orbit(tuple(target), rng.uniform(0.26, 0.36), azimuth, elevation))
        )
    return images


def _distractor(world: World, target: np.ndarray, azimuth: float, rng: np.random.Generator):
    """A training object lying near the target (never a held-out one: those are only queried), and
    never between the camera and the target."""
    pool = train_objects()
    for _ in range(SPAWN_TRIES):  # an object whose every drop diverges (World.spawn): another one
        spec = get_object(pool[int(rng.integers(len(pool)))])
        r, a = rng.uniform(*DISTRACTOR_RING), azimuth + rng.uniform(math.pi / 3, 5 * math.pi / 3)
        try:
            return world.spawn(
                spec, xy=(target[0] + r * math.cos(a), target[1] + r * math.sin(a)), settle=False
            )
        except DropDiverged:
            continue
    raise DropDiverged(f"no distractor could be dropped in {SPAWN_TRIES} tries")
