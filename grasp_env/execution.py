"""Grasp execution: the Panda's motions in the environment's pybullet client, and their outcome.

:class:`GraspExecutor` runs what one action of :class:`grasp_env.env.CategoryGraspEnv` asks for —
a whole grasp (joint-space move to the pre-grasp pose, straight-line approach, close, lift, hold)
or one end-effector step — in a simulation the task has built (table, robot, objects), and says
what happened: success, the failure reason (``FAILURE_REASONS``), the lift, the contacts. The task
(scenes, camera, target choice, observations) lives in :mod:`grasp_env.env`; the executor knows
only pybullet body ids.

Collisions: arm links (``robot.ARM_LINKS``) touching the table, a non-target object, or the target,
and fingers touching the table or a non-target object abort a motion that is checked ("collision").
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from grasp_env import robot as robot_mod
from grasp_env.robot import FINGER_JOINTS, MAX_OPENING_M, ExecutionParams, Panda

FAILURE_REASONS = ("missed", "slipped", "collision", "unreachable", "physics")
#: Joint-space move to the pre-grasp pose (s), settling after it (s), closing the fingers (s).
PREGRASP_MOVE_S = 1.2
SETTLE_S = 0.15
CLOSE_S = 0.6
#: Speeds of the straight-line approach and of the lift (m/s).
APPROACH_SPEED_M_S = 0.12
LIFT_SPEED_M_S = 0.15
#: Spacing of the approach's and the lift's IK waypoints (m).
WAYPOINT_SPACING_M = 0.005


class GraspExecutor:
    """Runs grasps and end-effector steps of ``robot`` among ``bodies`` in pybullet client ``client``.

    Args:
        client: the pybullet client id of the simulation.
        robot: the :class:`grasp_env.robot.Panda` in it.
        table: body id of the table (its top face at ``table_top_z_m``).
        bodies: instance id -> body id of every object; ``target_body`` the one to grasp.
        execution: the motion's parameters (pre-grasp offset, lift, success height, hold time, IK
            tolerances).
        time_step_s: the simulation's time step.
        table_top_z_m: objects whose base falls 0.3 m below it left the table (not a blow-up).
        on_frame: called every ``frame_every_s`` of simulated time during the motions (e.g. to
            record video frames); None: nothing is called.
        alternatives: body ids that may be grasped instead of the target (a task that names only
            a category: its other objects): the fingers may touch them, and one held by both
            fingers once they close becomes the target of the rest of the grasp.

    The target's resting height is read when the executor is built (the task builds one per
    episode, after the scene has settled).
    """

    def __init__(self, client: int, robot: Panda, table: int, bodies: dict[int, int], target_body: int,
                 execution: ExecutionParams, time_step_s: float, table_top_z_m: float,
                 on_frame: Callable[[], None] | None = None, frame_every_s: float = 0.1,
                 alternatives=()):
        self.client, self.robot, self.table = int(client), robot, int(table)
        self.bodies, self.target_body = dict(bodies), int(target_body)
        self.execution, self.dt = execution, float(time_step_s)
        self.table_top_z_m = float(table_top_z_m)
        self.on_frame = on_frame
        self.frame_every_steps = max(1, int(round(frame_every_s / self.dt)))
        self.rest_z_m = self.com_z(self.target_body)
        self.alternatives = {int(b): self.com_z(int(b)) for b in alternatives}  # body -> resting height
        self.last_collisions: list[str] = []
        self._steps_since_frame = 0

    # ---- state ---------------------------------------------------------------------------------

    def com_z(self, body: int) -> float:
        """Height of a body's centre of mass (m)."""
        return float(p.getBasePositionAndOrientation(body, physicsClientId=self.client)[0][2])

    def lift_m(self) -> float:
        """How far the target's centre of mass is above its resting height (m)."""
        return self.com_z(self.target_body) - self.rest_z_m

    def grasped(self) -> bool:
        """Both fingers touch the target."""
        left, right = self.robot.finger_contacts(self.target_body)
        return left > 0 and right > 0

    def blown_up(self) -> bool:
        """Non-finite or runaway state of an object or the arm (objects fallen off the table aside)."""
        for body in self.bodies.values():
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            lin, ang = p.getBaseVelocity(body, physicsClientId=self.client)
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
                return True
            if pos[2] < self.table_top_z_m - 0.3:
                continue  # fell off the table's edge (there is no floor): gone, not a blow-up
            if np.linalg.norm(lin) > 10.0 or np.linalg.norm(ang) > 200.0 or abs(pos[0]) > 3 \
                    or abs(pos[1]) > 3 or pos[2] > 3:
                return True
        return not np.all(np.isfinite(self.robot.arm_q()))

    def collisions(self) -> list[str]:
        """Forbidden contacts of the robot now: ``"table"`` and ``"object <instance id>"`` entries."""
        hits = []
        all_links = robot_mod.ARM_LINKS + FINGER_JOINTS
        if self.robot.touching(self.table, all_links):
            hits.append("table")
        for iid, body in self.bodies.items():
            graspable = body == self.target_body or body in self.alternatives
            links = robot_mod.ARM_LINKS if graspable else all_links
            if self.robot.touching(body, links):
                hits.append(f"object {iid}")
        self.last_collisions = hits
        return hits

    # ---- motions -------------------------------------------------------------------------------

    def simulate(self, n: int, check_collisions: bool = False) -> str | None:
        """Step ``n`` times; returns ``"physics"`` on a blow-up, ``"collision"`` if checked and hit."""
        for k in range(n):
            p.stepSimulation(physicsClientId=self.client)
            if self.on_frame is not None:
                self._steps_since_frame += 1
                if self._steps_since_frame >= self.frame_every_steps:
                    self._steps_since_frame = 0
                    self.on_frame()
            if k % 4 == 3 or k == n - 1:
                if self.blown_up():
                    return "physics"
                if check_collisions and self.collisions():
                    return "collision"
        return None

    def move_joints(self, q_goal, duration_s: float, check: bool) -> str | None:
        """Joint-space move to ``q_goal`` (smooth start and stop), then settle ``SETTLE_S``."""
        q0 = self.robot.arm_q()
        n = max(2, int(round(duration_s / self.dt)))
        for k in range(1, n + 1):
            s = k / n
            s = s * s * (3 - 2 * s)
            self.robot.command_arm(q0 + s * (np.asarray(q_goal) - q0))
            err = self.simulate(1, check_collisions=check and k % 4 == 0)
            if err:
                return err
        return self.simulate(int(SETTLE_S / self.dt), check_collisions=check)

    def move_line(self, p0, p1, quat, duration_s: float, check: bool) -> str | None:
        """Straight-line grasp-frame motion from ``p0`` to ``p1`` (world, m) at orientation ``quat``;
        ``"unreachable"`` when a waypoint's IK residual exceeds the tolerance."""
        p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
        n_way = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / WAYPOINT_SPACING_M)))
        per = max(1, int(round(duration_s / self.dt / n_way)))
        q = self.robot.arm_q()
        for k in range(1, n_way + 1):
            target = p0 + (p1 - p0) * k / n_way
            q, pos_err, _ = self.robot.solve_ik(target, quat, seed_q=q, rest_q=q, iterations=1)
            if pos_err > self.execution.ik_tolerance_m:
                return "unreachable"
            self.robot.command_arm(q)
            err = self.simulate(per, check_collisions=check)
            if err:
                return err
        return None

    # ---- one grasp -------------------------------------------------------------------------------

    def execute_grasp(self, position, quat, opening_m: float, attempt: int = 1) -> dict:
        """Run one grasp of the grasp frame (link 11) at ``position`` (world, m) and ``quat`` (x, y, z,
        w; unit), the hand opened to ``opening_m`` before the approach. Returns the outcome:
        ``success``, ``failure_reason`` (None or one of ``FAILURE_REASONS``), ``physics_error``,
        ``collision_with``, ``lift_height_m``, ``max_lift_height_m``, ``finger_contacts``,
        ``ik_error_m``, ``held_s``, ``attempt`` and, once the fingers have closed, ``grasped_id``
        (the instance id of the object grasped: the target's, or an alternative's)."""
        ex = self.execution
        out = {"success": False, "failure_reason": None, "physics_error": False, "collision_with": [],
               "lift_height_m": 0.0, "max_lift_height_m": 0.0, "finger_contacts": (0, 0),
               "ik_error_m": 0.0, "held_s": 0.0, "attempt": int(attempt)}
        position = np.asarray(position, dtype=np.float64)
        approach = Rotation.from_quat(quat).as_matrix()[:, 2]
        pre = position - ex.pregrasp_offset_m * approach
        q_pre, e_pre, r_pre = self.robot.solve_ik(pre, quat, iterations=6)
        _, e_grasp, r_grasp = self.robot.solve_ik(position, quat, seed_q=q_pre, rest_q=q_pre, iterations=6)
        out["ik_error_m"] = max(e_pre, e_grasp)
        if max(e_pre, e_grasp) > ex.ik_tolerance_m or max(r_pre, r_grasp) > ex.ik_tolerance_rad:
            out["failure_reason"] = "unreachable"
            return out

        def fail(reason):
            out["failure_reason"] = reason
            out["physics_error"] = reason == "physics"
            if reason == "collision":
                out["collision_with"] = list(self.last_collisions)
            out["finger_contacts"] = self.robot.finger_contacts(self.target_body)
            out["lift_height_m"] = self.lift_m()
            return out

        self.robot.command_gripper(opening_m)
        err = self.move_joints(q_pre, PREGRASP_MOVE_S, check=True)
        if err:
            return fail(err)
        err = self.move_line(pre, position, quat, ex.pregrasp_offset_m / APPROACH_SPEED_M_S, check=True)
        if err:
            return fail(err)
        self.robot.command_gripper(0.0)
        err = self.simulate(int(CLOSE_S / self.dt))
        if err:
            return fail(err)
        if not self.grasped():  # another object that may be grasped instead, held?
            for body, rest_z in self.alternatives.items():
                left, right = self.robot.finger_contacts(body)
                if left > 0 and right > 0:
                    self.alternatives[self.target_body] = self.rest_z_m
                    self.target_body, self.rest_z_m = body, rest_z
                    del self.alternatives[body]
                    break
        out["grasped_id"] = next((iid for iid, b in self.bodies.items() if b == self.target_body), None)
        if not self.grasped():
            return fail("missed")
        # lift straight up in the world, whatever the approach was
        p_now, q_now = self.robot.grasp_pose()
        err = self.move_line(p_now, p_now + np.array([0, 0, ex.lift_height_m]), q_now,
                             ex.lift_height_m / LIFT_SPEED_M_S, check=False)
        if err == "physics":
            return fail(err)
        out["max_lift_height_m"] = self.lift_m()
        if err == "unreachable" or self.lift_m() < ex.success_height_m or not self.grasped():
            return fail("slipped" if self.lift_m() > 0.01 or self.grasped() else "missed")
        held = 0.0
        n = int(round(ex.hold_time_s / self.dt))
        for _ in range(0, n, 6):
            err = self.simulate(6)
            if err:
                return fail(err)
            out["max_lift_height_m"] = max(out["max_lift_height_m"], self.lift_m())
            if not self.grasped() or self.lift_m() < ex.success_height_m:
                out["held_s"] = held
                return fail("slipped")
            held += 6 * self.dt
        out.update(held_s=held, success=True, finger_contacts=self.robot.finger_contacts(self.target_body),
                   lift_height_m=self.lift_m())
        return out

    # ---- one end-effector step ---------------------------------------------------------------

    def step_end_effector(self, position, quat, opening_m: float, duration_s: float) -> dict:
        """Command the grasp frame toward ``position``/``quat`` (one IK solve) and the finger gap to
        ``opening_m``, simulate ``duration_s``. Returns ``physics_error``, ``ik_error_m``,
        ``collision_with``, ``lift_height_m``, ``grasped``, ``finger_contacts``."""
        q_now = self.robot.arm_q()
        q, pos_err, _ = self.robot.solve_ik(position, quat, seed_q=q_now, rest_q=q_now, iterations=2)
        self.robot.command_arm(q)
        self.robot.command_gripper(float(np.clip(opening_m, 0.0, MAX_OPENING_M)))
        err = self.simulate(int(round(duration_s / self.dt)))
        if err == "physics":
            return {"physics_error": True, "ik_error_m": pos_err, "collision_with": [], "lift_height_m": 0.0,
                    "grasped": False, "finger_contacts": (0, 0)}
        return {"physics_error": False, "ik_error_m": pos_err, "collision_with": self.collisions(),
                "lift_height_m": self.lift_m(), "grasped": self.grasped(),
                "finger_contacts": self.robot.finger_contacts(self.target_body)}
