"""Pokes (paper 3.3): a probe pressed down into the object until the force reaches a threshold.

The reading is the normal force (N) the probe's contacts report, sampled every physics step against
the probe's depth (mm) below the point of first contact: a tactile series whose slope follows the
object's material (curiosity.robot.sim.materials). The probe moves slowly (quasi-static), so the
reading is dominated by stiffness, not by damping. The object must stay put: a poke during which it
slides or tilts is discarded, and the caller retries at another point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from curiosity.robot.sim.camera import View
from curiosity.robot.sim.grasp import GRASP_SPAN
from curiosity.robot.sim.objects import ObjectSpec
from curiosity.robot.sim.world import World

PROBE_RADIUS = 0.006
PROBE_HALF_LENGTH = 0.02
SPEED = 0.004  # m/s
THRESHOLD = 8.0  # N
MAX_DEPTH = 0.02  # m: give up (discard) if the threshold is not reached by then
MAX_SLIP = 0.002  # m
MAX_TILT_DEG = 2.0
MAX_POINTS = 64


@dataclass
class PokeResult:
    image: np.ndarray
    series: list[tuple[float, float]]  # (depth mm, force N)
    point: tuple[float, float]


class PokeDiscarded(Exception):
    """The object moved or the probe missed: not a valid poke."""


def _tilt_deg(q0, q1) -> float:
    d = abs(float(np.dot(q0, q1)))
    return float(np.degrees(2 * np.arccos(min(1.0, d))))


def poke(world: World, spec: ObjectSpec, rng: np.random.Generator) -> PokeResult:
    world.reset(rng)
    obj = world.spawn(spec)
    c = world.client
    lo, hi = obj.aabb(c)
    centre = (lo + hi) / 2
    image = world.render(View.top_down(float(centre[0]), float(centre[1]), GRASP_SPAN))

    # a point inside the object: part way from its centre toward one of its outline points, where a
    # ray from above meets the object (not the table: mugs and L shapes have holes and notches)
    pts = obj.world_points(c)
    for _ in range(8):
        target = pts[int(rng.integers(len(pts)))]
        xy = centre[:2] + rng.uniform(0.0, 0.45) * (target[:2] - centre[:2])
        hit = p.rayTest([xy[0], xy[1], hi[2] + 0.05], [xy[0], xy[1], 0.0], physicsClientId=c)[0]
        if hit[0] == obj.body:
            break
    else:
        raise PokeDiscarded("the probe would miss the object")
    surface = hit[3][2]

    col = p.createCollisionShape(
        p.GEOM_CYLINDER, radius=PROBE_RADIUS, height=2 * PROBE_HALF_LENGTH, physicsClientId=c
    )
    start = [xy[0], xy[1], surface + PROBE_HALF_LENGTH + 0.0003]
    probe = p.createMultiBody(0.05, col, -1, start, physicsClientId=c)
    cid = p.createConstraint(
        probe, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], start, physicsClientId=c
    )
    pos0, orn0 = obj.pose(c)
    dz = SPEED / 240.0
    z = start[2]
    series: list[tuple[float, float]] = []
    contact_z = None
    for _ in range(int((MAX_DEPTH + 0.003) / dz)):
        z -= dz
        p.changeConstraint(cid, [xy[0], xy[1], z], maxForce=200.0, physicsClientId=c)
        world.step()
        force = sum(cp[9] for cp in p.getContactPoints(probe, obj.body, physicsClientId=c))
        pz = p.getBasePositionAndOrientation(probe, physicsClientId=c)[0][2]
        if contact_z is None:
            if force <= 0.0:
                continue
            contact_z = pz
        depth_mm = (contact_z - pz) * 1000.0
        if series and depth_mm <= series[-1][0]:
            continue  # the probe held still for a step: keep depths increasing
        series.append((round(depth_mm, 5), round(float(force), 5)))
        if force >= THRESHOLD:
            break
    pos1, orn1 = obj.pose(c)
    if contact_z is None or not series or series[-1][1] < THRESHOLD or len(series) < 3:
        raise PokeDiscarded("the threshold was not reached")
    if np.linalg.norm((pos1 - pos0)[:2]) > MAX_SLIP or _tilt_deg(orn0, orn1) > MAX_TILT_DEG:
        raise PokeDiscarded("the object slipped or tilted")
    if len(series) > MAX_POINTS:  # keep the ends, thin the middle
        keep = np.unique(np.linspace(0, len(series) - 1, MAX_POINTS).round().astype(int))
        series = [series[i] for i in keep]
    return PokeResult(image, series, (float(xy[0]), float(xy[1])))


def fit_line(series) -> tuple[float, float]:
    """Least-squares (slope, intercept) of reading against time/depth: the paper's poke target."""
    s = np.asarray(series, dtype=float)
    slope, intercept = np.polyfit(s[:, 0], s[:, 1], 1)
    return float(slope), float(intercept)
