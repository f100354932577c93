"""The Franka Panda of ``pybullet_data/franka_panda/panda.urdf``: kinematics, gripper and contacts.

Conventions (docs/CONVENTIONS.md, "Robot"):

* arm joints 0-6, finger joints 9 and 10 (each 0-0.04 m, so the hand opens 8 cm at most);
  pybullet ignores the URDF's ``<mimic>``, so the fingers are tied by a gear constraint and both
  are driven to the same target;
* the grasp frame is link 11 (``panda_grasptarget``), between the fingertips: its z axis is the
  approach direction (from the palm toward the fingertips), its y axis the fingers' closing axis;
  the fingertips reach ~1.1 cm beyond its origin and the palm sits ~3.5 cm behind it;
* quaternions are pybullet's (x, y, z, w); positions in metres, world frame z up.

A :class:`Panda` lives in one pybullet client (``client`` id); nothing here uses pybullet's default
client, so several environments and a planner's scratch scene coexist in one process.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data
from scipy.spatial.transform import Rotation

from simdata.utils.checks import check_number

ARM_JOINTS = (0, 1, 2, 3, 4, 5, 6)
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
GRASP_LINK = 11
#: Robot links that must never touch anything but the target's grasped part (base excluded:
#: it stands on the table).
ARM_LINKS = (1, 2, 3, 4, 5, 6, 7, 8)
MAX_OPENING_M = 0.08
FINGER_MAX_M = 0.04
#: Default base position in the environment's world frame (table top z = 0, objects near x = 0).
DEFAULT_BASE_POSITION = (-0.5, 0.0, 0.0)
#: Home configuration: hand 0.5 m above the table, 0.28 m in front of the base, pointing down
#: (clear of the tallest objects at the table centre).
HOME_Q = (0.0, -0.855, 0.0, -2.356, 0.0, 1.5, 0.785)
#: Null-space rest pose of the IK (elbow up, wrist down): keeps solutions in one family.
REST_Q = (0.0, 0.2, 0.0, -2.2, 0.0, 2.4, 0.785)
ARM_FORCES_NM = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_FORCE_N = 40.0


@dataclass(frozen=True)
class ExecutionParams:
    """How the environment executes a grasp; the planner plans for exactly these motions.

    Attributes:
        pregrasp_offset_m: the pre-grasp pose lies this far back along the approach axis.
        lift_height_m: straight-up lift after closing.
        success_height_m: the lift that counts as a success (held for ``hold_time_s``).
        hold_time_s: simulated time the object must stay lifted and held by both fingers.
        ik_tolerance_m, ik_tolerance_rad: largest IK residual of an executable grasp.
        plan_margin: the planner accepts a grasp only with this fraction of the IK tolerances
            (the straight-line motion between IK poses drifts a little from each solution).
    """

    pregrasp_offset_m: float = 0.10
    lift_height_m: float = 0.20
    success_height_m: float = 0.10
    hold_time_s: float = 1.0
    ik_tolerance_m: float = 0.01
    ik_tolerance_rad: float = 0.1
    plan_margin: float = 0.55

    def __post_init__(self):
        for name in ("pregrasp_offset_m", "lift_height_m", "success_height_m", "hold_time_s", "ik_tolerance_m",
                     "ik_tolerance_rad", "plan_margin"):
            v = getattr(self, name)
            check_number(v, name, 0.0, lo_open=True)
        if self.lift_height_m < self.success_height_m:
            raise ValueError(f"lift_height_m ({self.lift_height_m}) must be >= success_height_m "
                             f"({self.success_height_m})")
        if self.plan_margin > 1:
            raise ValueError(f"plan_margin must be in (0, 1], got {self.plan_margin!r}")


def _limits(body: int, client: int):
    lo, hi = [], []
    for j in ARM_JOINTS + FINGER_JOINTS:
        info = p.getJointInfo(body, j, physicsClientId=client)
        lo.append(info[8])
        hi.append(info[9])
    return np.array(lo), np.array(hi)


def quat_to_matrix(quat) -> np.ndarray:
    """(3, 3) rotation of a pybullet (x, y, z, w) quaternion (normalised first)."""
    return Rotation.from_quat(np.asarray(quat, dtype=np.float64)).as_matrix()


def matrix_to_quat(R) -> np.ndarray:
    """(4,) pybullet (x, y, z, w) quaternion of a (3, 3) rotation, with w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return q if q[3] >= 0 else -q


class Panda:
    """A Panda loaded into pybullet client ``client`` with a fixed base.

    Args:
        client: pybullet physics client id.
        base_position: (3,) world position of the base (m).
        base_yaw_rad: rotation of the base about world z.
        finger_friction: lateral friction of the finger pads (rubber-like).
    """

    def __init__(self, client: int, base_position=DEFAULT_BASE_POSITION, base_yaw_rad: float = 0.0,
                 finger_friction: float = 1.2):
        self.client = client
        self.base_position = np.asarray(base_position, dtype=np.float64).reshape(3)
        quat = p.getQuaternionFromEuler([0.0, 0.0, base_yaw_rad])
        self.body = p.loadURDF(
            str(pybullet_data.getDataPath()) + "/franka_panda/panda.urdf",
            self.base_position.tolist(), quat, useFixedBase=True,
            flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT, physicsClientId=client,
        )
        self.lower, self.upper = _limits(self.body, client)
        self.ranges = self.upper - self.lower
        # Gear constraint: the fingers move as one, as the real hand's mimic joint does, so a
        # closing hand centres the object between the pads instead of pushing it with one finger.
        c = p.createConstraint(self.body, FINGER_JOINTS[0], self.body, FINGER_JOINTS[1], p.JOINT_GEAR,
                               [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client)
        p.changeConstraint(c, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=client)
        for j in FINGER_JOINTS:
            p.changeDynamics(self.body, j, lateralFriction=finger_friction, spinningFriction=0.003,
                             rollingFriction=0.0, frictionAnchor=True, physicsClientId=client)
        for j in range(p.getNumJoints(self.body, physicsClientId=client)):
            p.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        self.reset()

    # ---- state ------------------------------------------------------------------------------

    def reset(self, q=HOME_Q, opening_m: float = MAX_OPENING_M) -> None:
        """Teleport the arm to ``q`` (7,) with the fingers at ``opening_m`` and hold it there."""
        q = np.asarray(q, dtype=np.float64).reshape(7)
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.client)
        for j in FINGER_JOINTS:
            p.resetJointState(self.body, j, opening_m / 2, 0.0, physicsClientId=self.client)
        self.command_arm(q)
        self.command_gripper(opening_m)

    def arm_q(self) -> np.ndarray:
        """(7,) current arm joint positions (rad)."""
        states = p.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def opening(self) -> float:
        """Current finger gap (m): the sum of the two finger joint positions."""
        states = p.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.client)
        return float(states[0][0] + states[1][0])

    def grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the grasp frame (link 11): position (3,), quaternion (4,) xyzw."""
        s = p.getLinkState(self.body, GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(s[4]), np.array(s[5])

    def forward(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Grasp-frame pose for arm configuration ``q`` (7,); the robot's state is restored."""
        saved = [p.getJointState(self.body, j, physicsClientId=self.client)[:2] for j in ARM_JOINTS]
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        pose = self.grasp_pose()
        for j, (pos, vel) in zip(ARM_JOINTS, saved):
            p.resetJointState(self.body, j, pos, vel, physicsClientId=self.client)
        return pose

    # ---- kinematics -------------------------------------------------------------------------

    def solve_ik(self, position, quat, seed_q=None, rest_q=REST_Q, iterations: int = 4):
        """Arm configuration that puts the grasp frame at (``position``, ``quat``).

        pybullet's damped-least-squares IK with the null space (joint limits, ``rest_q``) is run
        ``iterations`` times, each restarted from the previous answer (one call stops short of the
        target near the workspace boundary); the robot's state is restored afterwards.

        Returns:
            (q (7,), position error (m), orientation error (rad)), errors measured by forward
            kinematics of the clipped solution, so they are the true residual.
        """
        position = np.asarray(position, dtype=np.float64).reshape(3)
        quat = np.asarray(quat, dtype=np.float64).reshape(4)
        quat = quat / np.linalg.norm(quat)
        seed_q = np.asarray(HOME_Q if seed_q is None else seed_q, dtype=np.float64)
        rest = list(rest_q) + [0.02, 0.02]
        saved = [p.getJointState(self.body, j, physicsClientId=self.client)[:2] for j in ARM_JOINTS]
        q = seed_q.copy()
        for _ in range(iterations):
            for j, v in zip(ARM_JOINTS, q):
                p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
            sol = p.calculateInverseKinematics(
                self.body, GRASP_LINK, position.tolist(), quat.tolist(),
                lowerLimits=self.lower.tolist(), upperLimits=self.upper.tolist(),
                jointRanges=self.ranges.tolist(), restPoses=rest,
                maxNumIterations=100, residualThreshold=1e-6, physicsClientId=self.client,
            )
            q = np.clip(np.array(sol[:7]), self.lower[:7], self.upper[:7])
        for j, v in zip(ARM_JOINTS, q):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        pos, qt = self.grasp_pose()
        for j, (pp, vel) in zip(ARM_JOINTS, saved):
            p.resetJointState(self.body, j, pp, vel, physicsClientId=self.client)
        pos_err = float(np.linalg.norm(pos - position))
        rot_err = float((Rotation.from_quat(qt).inv() * Rotation.from_quat(quat)).magnitude())
        return q, pos_err, rot_err

    # ---- control ----------------------------------------------------------------------------

    def command_arm(self, q) -> None:
        """Position-control targets for the arm joints (7,)."""
        p.setJointMotorControlArray(
            self.body, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=[float(v) for v in q],
            forces=ARM_FORCES_NM, positionGains=[0.3] * 7, velocityGains=[1.0] * 7,
            physicsClientId=self.client,
        )

    def command_gripper(self, opening_m: float, force_n: float = FINGER_FORCE_N) -> None:
        """Drive both fingers toward a gap of ``opening_m`` (clipped to [0, 0.08])."""
        half = float(np.clip(opening_m, 0.0, MAX_OPENING_M)) / 2
        p.setJointMotorControlArray(
            self.body, FINGER_JOINTS, p.POSITION_CONTROL, targetPositions=[half, half],
            forces=[force_n, force_n], positionGains=[0.05, 0.05], physicsClientId=self.client,
        )

    # ---- contacts ---------------------------------------------------------------------------

    def finger_contacts(self, body: int) -> tuple[int, int]:
        """Number of contact points of the (left, right) finger with ``body``."""
        return tuple(
            len(p.getContactPoints(self.body, body, linkIndexA=j, physicsClientId=self.client))
            for j in FINGER_JOINTS
        )

    def touching(self, body: int, links=ARM_LINKS, margin_m: float = 0.0) -> list[int]:
        """Robot links among ``links`` in contact with (or within ``margin_m`` of) ``body``."""
        if margin_m > 0:
            pts = p.getClosestPoints(self.body, body, margin_m, physicsClientId=self.client)
        else:
            pts = p.getContactPoints(self.body, body, physicsClientId=self.client)
        return sorted({pt[3] for pt in pts if pt[3] in links})
