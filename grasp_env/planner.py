"""Grasp planning from a category-level pose: (category, R, t, size) -> a Panda grasp.

The planner never sees the object's shape. Each category has grasp *templates* in its canonical
(NOCS) frame, placed from the estimated box ``size`` alone, on the parts that fit the Panda's
8 cm opening (docs/CONVENTIONS.md, "Robot"): a bottle's cap/neck (its body when narrow),
a can's body, a bowl's or mug's rim as a pinch, a mug's handle, a camera's top across its depth
or its lens barrel, a laptop's screen top edge (the opening angle is inferred from the box's
aspect) or its base's front edge. Symmetric categories get every template at ``n_yaw`` angles
about y. Pose and size errors move the templates off the parts: that is what the benchmark
measures.

Frames and conventions:

* the object box frame: ``p_world = R @ c_m + t`` for a metric canonical point ``c_m`` (box
  centred, y up; ``size`` the box extents along R's columns) — the NOCS frame scaled by
  ``scale``; mugs are box-centred here (see :func:`mug_body_to_box` for SPD's body-centred poses);
* a grasp is the pose of the Panda's link 11 (z = approach, y = closing axis) plus the finger gap
  to open to (:mod:`grasp_env.robot`); ``Grasp.action()`` is the environment's grasp action.

Feasibility is checked in a private pybullet scene holding the same Panda, the table and boxes:
IK residual at the pre-grasp and grasp poses, no contact of any link with the table or the other
objects' boxes, no contact of the palm or arm with the target's box (the fingers may enter it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from grasp_env import robot as robot_mod
from grasp_env.robot import MAX_OPENING_M, ExecutionParams, Panda, matrix_to_quat
from simdata import categories
from simdata.physics import PhysicsWorld

#: Room left between each finger and the part when the hand opens (m), so opening >= width + 2x.
FINGER_CLEARANCE_M = 0.004
#: Typical screen-height / base-depth ratio of a laptop (simdata's laptops: 0.85-0.95; real ones).
LAPTOP_SCREEN_RATIO = 0.90
#: Opening angles a laptop on a desk is assumed to have (a lid opened less than 75 degrees is
#: rare; below 90 the box alone cannot place the lid's top edge).
LAPTOP_OPENING_DEG = (75.0, 150.0)
LAPTOP_BASE_THICKNESS_M = 0.018


@dataclass(frozen=True)
class Template:
    """One grasp in the canonical frame (metres): point, approach and closing directions."""

    name: str
    part: str
    point: np.ndarray
    approach: np.ndarray
    closing: np.ndarray
    width_m: float  # expected extent of the part along the closing axis
    opening_m: float  # finger gap to open to before the approach
    prior: float


@dataclass
class Grasp:
    """A world-frame grasp: link-11 pose, finger gap, and where it came from."""

    position: np.ndarray
    quat: np.ndarray  # (x, y, z, w)
    opening_m: float
    width_m: float
    template: str
    part: str
    score: float

    @property
    def rotation(self) -> np.ndarray:
        return Rotation.from_quat(self.quat).as_matrix()

    def action(self) -> np.ndarray:
        """The environment's grasp action ``[x, y, z, qx, qy, qz, qw, opening]`` (float32)."""
        return np.concatenate([self.position, self.quat, [self.opening_m]]).astype(np.float32)


@dataclass
class PlanResult:
    """The chosen grasp (None if none is feasible) and each evaluated candidate's verdict."""

    grasp: Grasp | None
    evaluated: list[tuple[Grasp, str]] = field(default_factory=list)
    num_candidates: int = 0

    @property
    def reason(self) -> str:
        """Why planning failed ("ok" if it did not): the most common verdict."""
        if self.grasp is not None:
            return "ok"
        if not self.evaluated:
            return "no_candidates"
        verdicts = [v for _, v in self.evaluated]
        return max(set(verdicts), key=verdicts.count)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _t(name, part, point, approach, closing, width, prior, opening=None) -> Template:
    a = _unit(approach)
    b = np.asarray(closing, dtype=np.float64)
    b = _unit(b - (b @ a) * a)
    width = float(width)
    if opening is None:
        opening = width + 2.5 * FINGER_CLEARANCE_M
    return Template(name, part, np.asarray(point, dtype=np.float64), a, b, width,
                    float(min(MAX_OPENING_M, opening)), float(prior))


def _yaws(n: int, full: bool = True) -> np.ndarray:
    return np.linspace(0, 2 * np.pi if full else np.pi, n, endpoint=False)


#: Deepest a side grasp reaches into a round part (m): the palm sits ~3.5 cm behind the grasp
#: point, so on a wide part lying down the hand closes on a chord above the axis, palm clear.
SIDE_GRASP_DEPTH_M = 0.022


def _side_grasps(name, part, y, width, prior, n_yaw, tilts_deg=(0.0, 35.0, 70.0), centre=(0.0, 0.0)):
    """Around a y-axis at height y: approach toward the axis (tilted from above), closing across;
    for a part of radius > ``SIDE_GRASP_DEPTH_M`` also a shallower grasp on the chord that depth in
    (the palm then stays clear of a part lying on its side)."""
    out = []
    r = width / 2
    shallow = r - SIDE_GRASP_DEPTH_M
    for th in _yaws(n_yaw):
        d = -np.array([np.cos(th), 0.0, np.sin(th)])  # horizontal, toward the axis
        tangent = np.cross([0.0, 1.0, 0.0], d)
        for tilt in np.deg2rad(tilts_deg):
            a = np.cos(tilt) * d + np.sin(tilt) * np.array([0.0, -1.0, 0.0])
            c = np.array([centre[0], y, centre[1]])
            out.append(_t(name, part, c, a, tangent, width, prior))
            if shallow > 0.004 and tilt == 0.0:
                chord = 2 * np.sqrt(max(r * r - shallow * shallow, 0.0))
                out.append(_t(name, part, c - shallow * d, a, tangent, chord, prior - 0.05,
                              opening=width + 2.5 * FINGER_CLEARANCE_M))
    return out


def _top_grasps(name, part, point, width, prior, n_yaw, opening=None, approach=(0, -1, 0)):
    """Top-down (along -y; ``approach`` (0, 1, 0): from the bottom) at ``point`` with the closing
    axis at n_yaw angles over 180°."""
    return [_t(name, part, point, approach, [np.cos(th), 0, np.sin(th)], width, prior, opening)
            for th in _yaws(n_yaw, full=False)]


def _laptop_screen(size) -> tuple[float, np.ndarray, np.ndarray]:
    """Opening angle (rad) and the screen's top-edge midpoint and direction u, from the box.

    With screen height H = k D (k = ``LAPTOP_SCREEN_RATIO``), base depth D, thickness t_b: a laptop
    opened by angle a has box height t_b + H sin a and box depth D + H max(0, -cos a); the angle
    that explains the observed (sx, sy) best is taken.
    """
    sx, sy, _ = size
    tb = min(LAPTOP_BASE_THICKNESS_M, 0.3 * sy)
    best = None
    for a in np.deg2rad(np.linspace(*LAPTOP_OPENING_DEG, 151)):
        D = max(sy - tb, 1e-3) / (LAPTOP_SCREEN_RATIO * np.sin(a))
        sx_pred = D + LAPTOP_SCREEN_RATIO * D * max(0.0, -np.cos(a))
        err = abs(sx_pred - sx)
        if best is None or err < best[0]:
            best = (err, a, D)
    _, a, D = best
    H = LAPTOP_SCREEN_RATIO * D
    hinge_x = -sx / 2 + H * max(0.0, -np.cos(a))
    u = np.array([np.cos(a), np.sin(a), 0.0])
    edge = np.array([hinge_x, -sy / 2 + tb, 0.0]) + H * u
    edge[0] = np.clip(edge[0], -sx / 2, sx / 2)
    edge[1] = min(edge[1], sy / 2)
    return float(a), edge, u


def category_templates(category: str, size, n_yaw: int = 12) -> list[Template]:
    """Grasp templates of ``category`` in its canonical frame for a box of extents ``size`` (3,) m.

    Raises:
        ValueError: unknown category or a size that is not three positive numbers.
    """
    cat = categories.get(category).name
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"size must be three positive extents in metres, got {size.tolist()}")
    sx, sy, sz = size
    h = sy / 2
    diam = max(sx, sz)
    out: list[Template] = []
    if cat == "can":
        d_top = min(0.025, 0.3 * sy)
        out += _top_grasps("body_top", "body", [0, h - d_top, 0], diam, 1.0, n_yaw)
        # A can is nearly the same at both ends: an estimate upside down still gets a grasp from above.
        out += _top_grasps("body_bottom", "body", [0, -h + d_top, 0], diam, 1.0, n_yaw, approach=(0, 1, 0))
        out += _side_grasps("body_side", "body", 0.0, diam, 0.8, n_yaw)
    elif cat == "bottle":
        cap_w = float(np.clip(0.45 * diam, 0.02, 0.05))
        out += _top_grasps("cap_top", "cap", [0, h - 0.015, 0], cap_w, 1.0, n_yaw, opening=cap_w + 0.035)
        out += _side_grasps("neck_side", "neck", h - 0.045, cap_w, 0.8, n_yaw, tilts_deg=(0.0, 45.0))
        out += _side_grasps("body_side", "body", -0.1 * sy, diam, 0.9, n_yaw)
    elif cat == "bowl":
        rho = diam / 2 - 0.005
        for th in _yaws(n_yaw):
            r = np.array([np.cos(th), 0.0, np.sin(th)])
            out.append(_t("rim_pinch", "rim", rho * r + [0, h - 0.012, 0], [0, -1, 0], r, 0.012, 1.0,
                          opening=0.045))
    elif cat == "mug":
        r = sz / 2
        axis_x = -sx / 2 + r
        rho = r - 0.004
        for th in _yaws(n_yaw):
            if abs(np.angle(np.exp(1j * th))) < np.deg2rad(50):
                continue  # the handle side
            rd = np.array([np.cos(th), 0.0, np.sin(th)])
            out.append(_t("rim_pinch", "body", np.array([axis_x, h - 0.012, 0]) + rho * rd, [0, -1, 0], rd,
                          0.012, 1.0, opening=0.045))
        # tilted from above, or from below for a mug lying upside down
        for tilt in np.deg2rad([0.0, 45.0, 80.0, -45.0, -80.0]):
            a = [-np.cos(tilt), -np.sin(tilt), 0.0]
            out.append(_t("handle", "handle", [sx / 2 - 0.007, 0.1 * sy, 0.0], a, [0, 0, 1], 0.012, 0.9,
                          opening=0.045))
    elif cat == "camera":
        depth_w = min(sx, 0.065)
        xc = 0.0 if sx <= 0.065 else -sx / 2 + depth_w / 2 + 0.002
        for sign in (1.0, -1.0):
            out.append(_t("top_across_depth", "body", [xc, h - 0.02, 0.0], [0, -1, 0], [sign, 0, 0],
                          depth_w, 1.0, opening=MAX_OPENING_M))
            # the same across the bottom, for a camera lying on its top
            out.append(_t("bottom_across_depth", "body", [xc, -h + 0.02, 0.0], [0, 1, 0], [sign, 0, 0],
                          depth_w, 0.9, opening=MAX_OPENING_M))
        # the same off the middle, deeper, when the middle is blocked: clear of a DSLR's prism hump
        # and of a central lens, but one side may hold a grip that makes the body too deep
        for zs in (0.3, -0.3):
            for sign in (1.0, -1.0):
                out.append(_t("top_across_depth_off", "body", [xc, h - 0.035, zs * sz], [0, -1, 0], [sign, 0, 0],
                              depth_w, 0.97, opening=MAX_OPENING_M))
        lens_w = float(np.clip(0.45 * sy, 0.03, 0.07))
        for sign in (1.0, -1.0):
            out.append(_t("lens_barrel", "lens", [sx / 2 - 0.02, -0.05 * sy, 0.0], [0, -1, 0], [0, 0, sign],
                          lens_w, 0.6))
        # a camera that settled on a side or its back: across its depth or height from that face
        for sign in (1.0, -1.0):
            out.append(_t("side_across_depth", "body", [xc, 0.0, sign * (sz / 2 - 0.02)], [0, 0, -sign], [1, 0, 0],
                          depth_w, 0.85, opening=MAX_OPENING_M))
            out.append(_t("side_across_height", "body", [0.0, 0.0, sign * (sz / 2 - 0.02)], [0, 0, -sign],
                          [0, 1, 0], sy, 0.8))
        out.append(_t("back_across_height", "body", [-sx / 2 + 0.02, 0.0, 0.0], [1, 0, 0], [0, 1, 0], sy, 0.75))
        narrow = int(np.argmin([sx, sz]))
        ax = np.eye(3)[[0, 2][narrow]]
        for sign in (1.0, -1.0):
            out.append(_t("narrow_side", "body", [0, h - 0.025, 0], [0, -1, 0], sign * ax,
                          [sx, sz][narrow], 0.7))
    elif cat == "laptop":
        a, edge, u = _laptop_screen(size)
        n = np.array([np.sin(a), -np.cos(a), 0.0])
        # Along the screen plane (pads on both faces), top-down, and in between: the lid leans
        # back up to 45° and a far laptop is out of the arm's reach for some of them.
        down = np.array([0.0, -1.0, 0.0])
        # Straight down only onto a lid within 25° of upright: pads pinching a lid leant farther
        # back meet it at a slant and slide off.
        down_prior = 0.9 if a <= np.deg2rad(115.0) else 0.4
        for approach, width, prior in ((-u, 0.012, 1.0), (_unit(-u + down), 0.02, 0.95), (down, 0.03, down_prior)):
            for dz in (0.0, 0.2 * sz, -0.2 * sz):
                for sign in (1.0, -1.0):
                    out.append(_t("screen_top", "screen", edge - 0.015 * u + [0, 0, dz], approach, sign * n,
                                  width, prior, opening=min(0.06, width + 0.04)))
        # From the lid's left or right edge (approach along -+z), pads parallel to the lid, at two
        # heights on it: reachable whichever way the laptop faces the robot.
        tb = min(LAPTOP_BASE_THICKNESS_M, 0.3 * sy)
        H_lid = float(edge[1] + h - tb) / max(float(np.sin(a)), 0.3)
        for frac in (0.75, 0.5):
            centre = edge - (1.0 - frac) * H_lid * u
            for zs in (1.0, -1.0):
                for tilt in (0.0, 45.0):
                    ap = _unit(np.cos(np.deg2rad(tilt)) * np.array([0, 0, -zs]) + np.sin(np.deg2rad(tilt)) * -u)
                    out.append(_t("screen_side", "screen", centre + [0, 0, zs * (sz / 2 - 0.015)], ap, n, 0.012,
                                  0.92, opening=0.05))
        for sign in (1.0, -1.0):
            out.append(_t("base_front", "base", [sx / 2 - 0.015, -h + LAPTOP_BASE_THICKNESS_M / 2, 0.0],
                          [-1, 0, 0], [0, sign, 0], LAPTOP_BASE_THICKNESS_M, 0.5))
    return out


def mug_body_to_box(R, t, size):
    """Convert an SPD body-centred mug pose (t on the body axis, box symmetric about it) to the
    box-centred one this planner uses.

    SPD's mug box spans +-(r + reach) along x around the body axis, r = size_z / 2; the true box
    spans [-r, r + reach], so its centre lies (size_x / 2 - r) / 2 toward +x and its x extent is
    size_x / 2 + r.
    """
    R = np.asarray(R, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    r = size[2] / 2
    shift = (size[0] / 2 - r) / 2
    new_size = size.copy()
    new_size[0] = size[0] / 2 + r
    return R, np.asarray(t, dtype=np.float64) + shift * R[:, 0], new_size


def _check_pose(R, t, size, name):
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{name}: R must be a finite (3, 3) rotation, got shape {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: R is not a rotation (R R^T != I or det < 0)")
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: t must be a finite (3,) vector, got {t.tolist()}")
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"{name}: size must be three positive extents, got {size.tolist()}")
    return Rotation.from_matrix(R).as_matrix(), t, size


class GraspPlanner:
    """Chooses a feasible grasp from templates (see the module docstring).

    Args:
        robot_base_position: the Panda's base in the world (the environment's).
        table_top_z_m: height of the table's top face.
        execution: the environment's :class:`grasp_env.robot.ExecutionParams` (pre-grasp offset,
            IK tolerances): a grasp is planned for the motion the environment will run.
        n_yaw: angles per symmetric template.
        max_checks: at most this many candidates are checked (best score first).
    """

    def __init__(self, robot_base_position=robot_mod.DEFAULT_BASE_POSITION, table_top_z_m: float = 0.0,
                 execution: ExecutionParams | None = None, n_yaw: int = 12, max_checks: int = 60):
        self.execution = ExecutionParams() if execution is None else execution
        if not isinstance(self.execution, ExecutionParams):
            raise ValueError(f"execution must be a grasp_env.robot.ExecutionParams, got {type(execution).__name__}")
        self.table_top_z_m = float(table_top_z_m)
        self.n_yaw = int(n_yaw)
        self.max_checks = int(max_checks)
        self.base = np.asarray(robot_base_position, dtype=np.float64)
        self._world = PhysicsWorld()
        self._client = self._world.client
        self.robot = Panda(self._client, self.base)
        # a table larger than any: the robot's reach ends well inside it
        self._table = self._world.add_table((4.0, 4.0), 0.1, self.table_top_z_m)
        self._boxes: list[tuple[int, int]] = []  # (body, collision shape) of the target and obstacles
        self._shapes_made = 0
        self.max_scratch_shapes = 256

    @classmethod
    def for_env(cls, info: dict, **kwargs) -> "GraspPlanner":
        """A planner for the environment whose ``reset``/``step`` returned ``info`` (its robot base,
        table height and execution parameters)."""
        return cls(robot_base_position=info["robot_base_position"], table_top_z_m=info["table_top_z_m"],
                   execution=info["execution"], **kwargs)

    @property
    def physics_client(self) -> int | None:
        """The pybullet client id of the planner's scratch scene (None once closed)."""
        return self._client

    def close(self):
        if self._client is not None:
            self._world.close()
            self._client = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    # ---- candidates -------------------------------------------------------------------------

    def candidates(self, category: str, R, t, size) -> list[Grasp]:
        """All template grasps in the world frame, best score first (feasibility unchecked)."""
        R, t, size = _check_pose(R, t, size, "target")
        out = []
        down = np.array([0.0, 0.0, -1.0])
        radial = t[:2] - self.base[:2]
        radial = radial / max(np.linalg.norm(radial), 1e-9)
        for tpl in category_templates(category, size, self.n_yaw):
            a = R @ tpl.approach
            b = R @ tpl.closing
            pos = R @ tpl.point + t
            x = np.cross(b, a)
            rot = np.stack([x, b, a], axis=1)
            # Coming from above is what the Panda does best; far from the centre costs balance.
            score = tpl.prior + 0.5 * float(a @ down) - 2.0 * float(np.linalg.norm((pos - t)[:2]))
            # Of the two equivalent hand rotations, prefer the palm's x axis pointing away from
            # the base: it keeps joint 7 near the middle of its range.
            score += 0.05 * float(x[:2] @ radial)
            out.append(Grasp(pos, matrix_to_quat(rot), tpl.opening_m, tpl.width_m, tpl.name, tpl.part, score))
        out.sort(key=lambda g: -g.score)
        return out

    # ---- feasibility --------------------------------------------------------------------------

    def _set_boxes(self, boxes):
        for body, _ in self._boxes:
            p.removeBody(body, physicsClientId=self._client)
        self._boxes = []
        # pybullet never frees a collision shape (removeCollisionShape only says "TODO: dealloc"):
        # the scratch world is rebuilt once it holds max_scratch_shapes, so nothing accumulates.
        self._shapes_made += len(boxes)
        if self._shapes_made > self.max_scratch_shapes:
            self._world.reset()
            self._table = self._world.add_table((4.0, 4.0), 0.1, self.table_top_z_m)
            self.robot = Panda(self._client, self.base)
            self._shapes_made = len(boxes)
        for R, t, size in boxes:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=(np.asarray(size) / 2).tolist(),
                                         physicsClientId=self._client)
            body = p.createMultiBody(0.0, col, basePosition=np.asarray(t).tolist(),
                                     baseOrientation=Rotation.from_matrix(R).as_quat().tolist(),
                                     physicsClientId=self._client)
            self._boxes.append((body, col))

    def _set_q(self, q, opening):
        for j, v in zip(robot_mod.ARM_JOINTS, q):
            p.resetJointState(self.robot.body, j, float(v), physicsClientId=self._client)
        for j in robot_mod.FINGER_JOINTS:
            p.resetJointState(self.robot.body, j, opening / 2, physicsClientId=self._client)

    def _hits(self, links, body, margin=0.0) -> bool:
        pts = p.getClosestPoints(self.robot.body, body, margin, physicsClientId=self._client)
        return any(pt[3] in links and pt[8] < margin for pt in pts)

    def check(self, grasp: Grasp) -> str:
        """Verdict on one candidate with the current boxes: ``ok``, ``too_wide``,
        ``unreachable`` or ``collision``."""
        if grasp.width_m + 2 * FINGER_CLEARANCE_M > MAX_OPENING_M + 1e-9:
            return "too_wide"
        R = grasp.rotation
        ex = self.execution
        pre = grasp.position - ex.pregrasp_offset_m * R[:, 2]
        q_pre, e1, r1 = self.robot.solve_ik(pre, grasp.quat, iterations=5)
        q, e2, r2 = self.robot.solve_ik(grasp.position, grasp.quat, seed_q=q_pre, rest_q=q_pre, iterations=5)
        if max(e1, e2) > ex.plan_margin * ex.ik_tolerance_m or max(r1, r2) > ex.plan_margin * ex.ik_tolerance_rad:
            return "unreachable"
        # The environment follows the straight approach line by IK from the pre-grasp pose:
        # check that line too (at 2 cm waypoints, each IK seeded from the one before).
        n_way = max(2, int(np.ceil(ex.pregrasp_offset_m / 0.02)))
        q_way = q_pre
        for k in range(1, n_way):
            q_way, e, _ = self.robot.solve_ik(pre + (grasp.position - pre) * k / n_way, grasp.quat, seed_q=q_way,
                                              rest_q=q_way, iterations=2)
            if e > ex.plan_margin * ex.ik_tolerance_m:
                return "unreachable"
        every = robot_mod.ARM_LINKS + robot_mod.FINGER_JOINTS
        target, others = self._boxes[0][0], [b for b, _ in self._boxes[1:]]
        try:
            for s in (0.0, 0.35, 0.7, 1.0):  # along the straight-line approach
                self._set_q(q_pre + s * (q - q_pre), grasp.opening_m)
                if self._hits(every, self._table, 0.002):
                    return "collision"
                if any(self._hits(every, b, 0.003) for b in others):
                    return "collision"
                links = every if s == 0.0 else robot_mod.ARM_LINKS
                if self._hits(links, target):
                    return "collision"
        finally:
            self.robot.reset()
        return "ok"

    def plan(self, category: str, R, t, size, obstacles=()) -> PlanResult:
        """The best feasible grasp on the target (R (3,3), t (3,) m, size (3,) m, world frame).

        Args:
            obstacles: other objects' boxes, each (R, t, size) in the world frame.
        """
        R, t, size = _check_pose(R, t, size, "target")
        obstacles = [_check_pose(*o, name=f"obstacles[{i}]") for i, o in enumerate(obstacles)]
        cands = self.candidates(category, R, t, size)
        self._set_boxes([(R, t, size)] + obstacles)
        result = PlanResult(None, [], len(cands))
        checked = 0
        for grasp in cands:
            verdict = self.check(grasp)
            result.evaluated.append((grasp, verdict))
            if verdict == "ok":
                result.grasp = grasp
                break
            checked += verdict != "too_wide"  # the width test costs nothing
            if checked >= self.max_checks:
                break
        return result
