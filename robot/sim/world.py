"""The tabletop: one PyBullet client (DIRECT mode), a textured table, and the episode's objects.

Every episode starts from `resetSimulation`, so an episode depends only on its own random stream and
not on what the process simulated before: that is what makes a run deterministic for a seed whatever
the number of worker processes.

Robot frame = world frame: origin at the centre of the workspace on the table top, z up, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data

from curiosity.robot.sim.camera import Camera, Light, Lighting
from curiosity.robot.sim.looks import Textures, table_style
from curiosity.robot.sim.objects import ObjectSpec, Part

DT = 1.0 / 240.0
WORKSPACE_RADIUS = 0.12  # objects are placed this close to the centre
SPAWN_TRIES = 3  # drops of an object before an episode gives up (World.spawn)


@dataclass
class Placed:
    """An object on the table in this episode."""

    spec: ObjectSpec
    body: int

    def pose(self, client: int) -> tuple[np.ndarray, tuple]:
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=client)
        return np.asarray(pos), orn

    def world_points(self, client: int) -> np.ndarray:
        pos, orn = self.pose(client)
        rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return self.spec.local_points() @ rot.T + pos

    def aabb(self, client: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = p.getAABB(self.body, physicsClientId=client)
        return np.asarray(lo), np.asarray(hi)


def footprint_widths(points_xy: np.ndarray, step_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Width of the footprint along each direction in [0, 180): (angles_deg, widths)."""
    angles = np.arange(0.0, 180.0, step_deg)
    rad = np.radians(angles)
    proj = points_xy @ np.stack([np.cos(rad), np.sin(rad)])
    return angles, proj.max(axis=0) - proj.min(axis=0)


def narrowest_direction(points_xy: np.ndarray) -> float:
    """The direction (degrees in [0, 180)) across which the footprint is narrowest."""
    angles, widths = footprint_widths(points_xy)
    return float(angles[int(np.argmin(widths))])


class DropDiverged(RuntimeError):
    """An object whose every drop made the physics diverge: the episode takes another object."""


class World:
    def __init__(self, width: int = 224, height: int = 224, light: Light = "mild"):
        self.client = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        self.camera = Camera(self.client, width, height)
        self.textures = Textures(self.client)
        self.light: Lighting | None = None
        self.light_kind = light  # how each look's light is drawn (camera.LIGHTS)
        self.rng: np.random.Generator | None = None
        self.table = -1

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)

    # -- episodes ----------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> None:
        c = self.client
        p.resetSimulation(physicsClientId=c)
        self.textures.clear()
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=DT, numSolverIterations=50, physicsClientId=c)
        self.rng = rng
        self.light = Lighting.sample(rng, self.light_kind)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.02], physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.02], physicsClientId=c)
        self.table = p.createMultiBody(0, col, vis, [0, 0, -0.02], physicsClientId=c)
        p.changeDynamics(self.table, -1, lateralFriction=0.6, physicsClientId=c)
        self.restyle_table(rng)

    def restyle_table(self, rng: np.random.Generator) -> None:
        """Another table top (texture and colour): between views, so that only the object recurs."""
        index, rgba = table_style(rng)
        p.changeVisualShape(
            self.table,
            -1,
            textureUniqueId=self.textures.table(index),
            rgbaColor=rgba,
            physicsClientId=self.client,
        )

    def spawn(
        self,
        spec: ObjectSpec,
        xy: tuple[float, float] | None = None,
        yaw: float | None = None,
        settle: bool = True,
    ) -> Placed:
        """Drops the object just above the table at (x, y) with yaw (random when not given).

        A drop whose settling makes the solver diverge (the pose turns NaN, and every later figure
        of the episode with it) is taken back and the object dropped again at another yaw (and
        place, where not given); after SPAWN_TRIES, DropDiverged. The first drop draws what it
        always did, so an episode that settles is the same as without the check. (Of the 1,000
        random_urdfs, urdf-168 diverges on every drop; the collector then takes another object.)"""
        for _ in range(SPAWN_TRIES):
            placed = self._drop(spec, xy, yaw, settle)
            pos, _ = p.getBasePositionAndOrientation(placed.body, physicsClientId=self.client)
            if np.isfinite(pos).all():
                return placed
            p.removeBody(placed.body, physicsClientId=self.client)
            yaw = None
        raise DropDiverged(f"{spec.object_id}: the physics diverged on each of {SPAWN_TRIES} drops")

    def _drop(self, spec: ObjectSpec, xy, yaw, settle: bool) -> Placed:
        c, rng = self.client, self.rng
        assert rng is not None, "reset() starts the episode first"
        if xy is None:
            r, a = WORKSPACE_RADIUS * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
            xy = (r * math.cos(a), r * math.sin(a))
        yaw = rng.uniform(0, 2 * math.pi) if yaw is None else yaw
        orn = p.getQuaternionFromEuler([0, 0, yaw])
        z = -float(spec.local_points()[:, 2].min()) + 0.002
        jitter = np.clip(rng.normal(0, 0.03, 3), -0.06, 0.06)
        if spec.urdf is not None:  # meshes without texture coordinates: the look's colour
            body = p.loadURDF(spec.urdf, [xy[0], xy[1], z], orn, physicsClientId=c)
            p.changeVisualShape(
                body,
                -1,
                rgbaColor=[*np.clip(np.asarray(spec.color) + jitter, 0, 1), 1.0],
                physicsClientId=c,
            )
        else:  # the texture carries the colours; the tint varies a little between episodes
            tint = [*np.clip(1.0 + jitter, 0, 1), 1.0]
            body = self._build(spec.parts, spec.mass, tint, [xy[0], xy[1], z], orn)
            tex = self.textures.look(spec.object_id, spec.look)
            for shape in range(len(spec.parts)):
                p.changeVisualShape(
                    body, -1, shapeIndex=shape, textureUniqueId=tex, physicsClientId=c
                )
        m = spec.material
        p.changeDynamics(
            body,
            -1,
            lateralFriction=m.friction,
            spinningFriction=0.001,
            rollingFriction=0.0005,
            contactStiffness=m.stiffness,
            contactDamping=m.damping,
            physicsClientId=c,
        )
        placed = Placed(spec, body)
        if settle:
            self.settle(placed)
        return placed

    def settle(self, obj: Placed, max_steps: int = 240) -> None:
        for _ in range(0, max_steps, 20):
            self.step(20)
            lin, ang = p.getBaseVelocity(obj.body, physicsClientId=self.client)
            if np.linalg.norm(lin) < 2e-3 and np.linalg.norm(ang) < 2e-2:
                return

    def _build(self, parts: tuple[Part, ...], mass: float, color, pos, orn) -> int:
        c = self.client
        kinds = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "sphere": p.GEOM_SPHERE}
        types = [kinds[q.kind] for q in parts]
        half = [list(q.dims) if q.kind == "box" else [0, 0, 0] for q in parts]
        radii = [q.dims[0] if q.kind != "box" else 0 for q in parts]
        lengths = [q.dims[1] if q.kind == "cylinder" else 0 for q in parts]
        poss = [list(q.pos) for q in parts]
        orns = [p.getQuaternionFromEuler([0, 0, q.yaw]) for q in parts]
        col = p.createCollisionShapeArray(
            types,
            radii=radii,
            halfExtents=half,
            lengths=lengths,
            collisionFramePositions=poss,
            collisionFrameOrientations=orns,
            physicsClientId=c,
        )
        vis = p.createVisualShapeArray(
            types,
            radii=radii,
            halfExtents=half,
            lengths=lengths,
            rgbaColors=[color] * len(parts),
            visualFramePositions=poss,
            visualFrameOrientations=orns,
            physicsClientId=c,
        )
        return p.createMultiBody(mass, col, vis, pos, orn, physicsClientId=c)

    # -- images ------------------------------------------------------------------------------------
    def render(self, view, segmentation: bool = False):
        """The episode's image of `view`; with `segmentation`, (image, body id per
        pixel) (Camera.render)."""
        assert self.light is not None and self.rng is not None, "reset() starts the episode first"
        return self.camera.render(view, self.light, self.rng, segmentation)
