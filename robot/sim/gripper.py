"""A floating parallel-jaw gripper: a palm and two prismatic fingers, moved by a fixed constraint.

No arm: an arm with IK costs about three times the simulation time and adds nothing to the data.
The jaws close along the palm's local x axis, so a gripper with yaw theta closes along
(cos theta, sin theta) in the robot frame. The jaw opens to 6 cm: narrower than many objects are
long, so that the angle decides whether they fit (robot/README.md, "Objects").
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

PALM_HALF = (0.065, 0.016, 0.012)
FINGER_HALF = (0.006, 0.011, 0.03)  # thickness (closing axis), width, half length
MAX_OPENING = 0.06
FINGER_REACH = PALM_HALF[2] + 2 * FINGER_HALF[2]  # palm centre to fingertip
PARK = (0.0, 0.8, 0.6)  # out of every camera's view


class Gripper:
    def __init__(self, client: int, grip_force: float = 30.0, move_force: float = 150.0):
        self.client, self.grip_force, self.move_force = client, grip_force, move_force
        c = client
        palm_c = p.createCollisionShape(p.GEOM_BOX, halfExtents=PALM_HALF, physicsClientId=c)
        palm_v = p.createVisualShape(
            p.GEOM_BOX, halfExtents=PALM_HALF, rgbaColor=[0.25, 0.25, 0.28, 1], physicsClientId=c
        )
        drop = [0, 0, -PALM_HALF[2] - FINGER_HALF[2]]
        fing_c = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=FINGER_HALF, collisionFramePosition=drop, physicsClientId=c
        )
        fing_v = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=FINGER_HALF,
            visualFramePosition=drop,
            rgbaColor=[0.7, 0.7, 0.72, 1],
            physicsClientId=c,
        )
        self.body = p.createMultiBody(
            1.0,
            palm_c,
            palm_v,
            PARK,
            linkMasses=[0.05, 0.05],
            linkCollisionShapeIndices=[fing_c, fing_c],
            linkVisualShapeIndices=[fing_v, fing_v],
            linkPositions=[[0, 0, 0], [0, 0, 0]],
            linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[drop, drop],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC] * 2,
            linkJointAxis=[[1, 0, 0], [-1, 0, 0]],
            physicsClientId=c,
        )
        for link in (0, 1):
            p.changeDynamics(
                self.body, link, lateralFriction=1.2, spinningFriction=0.003, physicsClientId=c
            )
        self.pos, self.yaw = np.asarray(PARK, dtype=float), 0.0
        self.cid = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], PARK, physicsClientId=c
        )
        self.set_opening(MAX_OPENING, instant=True)

    # joint value = distance of a finger's centre from the palm centre
    @staticmethod
    def _q(opening: float) -> float:
        return opening / 2 + FINGER_HALF[0]

    def set_opening(self, opening: float, instant: bool = False) -> None:
        q = self._q(opening)
        for j in (0, 1):
            if instant:
                p.resetJointState(self.body, j, q, physicsClientId=self.client)
            p.setJointMotorControl2(
                self.body,
                j,
                p.POSITION_CONTROL,
                targetPosition=q,
                force=self.grip_force,
                maxVelocity=0.25,
                physicsClientId=self.client,
            )

    def opening(self) -> float:
        q = [p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in (0, 1)]
        return float(sum(q) - 2 * FINGER_HALF[0])

    def teleport(self, pos, yaw: float) -> None:
        """Jumps to a pose; only where nothing is touched (approach heights, parking)."""
        orn = p.getQuaternionFromEuler([0, 0, yaw])
        p.resetBasePositionAndOrientation(self.body, pos, orn, physicsClientId=self.client)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.pos, self.yaw = np.asarray(pos, dtype=float), yaw
        self._hold()

    def park(self) -> None:
        self.teleport(PARK, 0.0)

    def move(
        self,
        world,
        pos,
        yaw: float | None = None,
        speed: float = 0.4,
        spin_speed: float = 3.0,
        settle: int = 0,
    ) -> None:
        """Moves the constraint target in a straight line at `speed` m/s,
        stepping the simulation."""
        pos = np.asarray(pos, dtype=float)
        yaw = self.yaw if yaw is None else yaw
        dist, turn = float(np.linalg.norm(pos - self.pos)), abs(yaw - self.yaw)
        n = max(1, int(math.ceil(max(dist / speed, turn / spin_speed) / (1 / 240.0))))
        start, yaw0 = self.pos.copy(), self.yaw
        for i in range(1, n + 1):
            a = i / n
            self.pos, self.yaw = start + a * (pos - start), yaw0 + a * (yaw - yaw0)
            self._hold()
            world.step()
        world.step(settle)

    def _hold(self) -> None:
        orn = p.getQuaternionFromEuler([0, 0, self.yaw])
        p.changeConstraint(
            self.cid, self.pos.tolist(), orn, maxForce=self.move_force, physicsClientId=self.client
        )

    def touching(self, body: int) -> tuple[bool, bool]:
        """Whether each finger touches `body`."""
        first, second = (
            len(p.getContactPoints(self.body, body, linkIndexA=j, physicsClientId=self.client)) > 0
            for j in (0, 1)
        )
        return first, second
