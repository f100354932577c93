"""One pybullet world for everything that simulates simdata objects: the scene sampler, the grasp
environment and its planner.

Public API::

    PhysicsWorld(client=None, time_step=1/240, gravity=(0, 0, -9.81), solver_iterations=50,
                 deterministic_overlapping_pairs=False)
        .client                       pybullet client id (a private DIRECT one when client is None)
        .reset()                      empty the world (pybullet resetSimulation), keep the settings
        .add_table(size_m, thickness_m, top_z_m=0.0, friction=None, restitution=None, rgba=None,
                   center_xy=(0, 0)) -> body
        .add_shape(shape, rotation, position, friction=0.6, mass=None, ...) -> body
        .object_pose(body) -> (4, 4)   world pose of the body's metric NOCS frame
        .set_object_pose(body, T); .translate(body, delta_m)
        .base_state(body) / .restore_base_state(body, state)   pybullet's raw COM pose, to undo moves
        .com_frame(body) -> (4, 4)    inertial frame in the link (NOCS) frame
        .remove(body)
        .step(n=1); .settle(min_s, max_s, bodies=None) -> simulated s
        .speeds(body) -> (|v| m/s, |w| rad/s); .at_rest(body)
        .min_distance(a, b, distance=0.0) -> m; .in_contact(a, b, margin_m=0.0) -> bool
        .world_vertices(body) -> (V, 3) render-mesh vertices in the world
        .shapes                       {body: ShapeInstance} of the bodies added by add_shape
        .tables                       bodies added by add_table
        .close()                      (also a context manager)
    mass_properties(shape, density=None) -> (mass kg, com (3,), inertia (3, 3))
    write_piece_files(shape, folder, prefix) -> [OBJ path per convex piece]
    shape_piece_files(shape) -> the same, written once per shape and process (cached)
    visual_mesh_args(shape) -> createVisualShape mesh kwargs, built once per distinct mesh
    convex_body_args(client, piece_files, scale) -> createMultiBody kwargs
    sample_hemisphere_pose(rng, centre, distance_m, elevation_deg, ...) -> (4, 4) camera pose
    MAX_COMPOUND_CHILDREN, DENSITY_KG_M3, MASS_RANGE_KG

Frames and units: world z up, metres, seconds, kilograms. A body added from a
:class:`simdata.shapes.ShapeInstance` is a compound of the shape's convex ``collision_parts``
scaled by ``scale_m``; its *link frame* is the shape's metric NOCS frame, so
``p_world = R @ (scale_m * c) + t`` with ``(R, t)`` from :meth:`PhysicsWorld.object_pose`.
pybullet reports the pose of a body's *inertial* frame (centre of mass, principal axes of the
inertia tensor); the world keeps each body's link-to-inertial transform and converts both ways.

Mass = density x volume (``DENSITY_KG_M3`` by category, clipped to ``MASS_RANGE_KG``), with the
centre of mass and inertia of the convex pieces (closed by construction).
"""
from __future__ import annotations

import atexit
import hashlib
import itertools
import os
import shutil
import tempfile
import weakref
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from simdata.camera import look_at
from simdata.shapes import ShapeInstance
from simdata.utils.atomic import atomic_write_text

#: pybullet's limit of children in one compound collision shape (MAX_COMPOUND_COLLISION_SHAPES).
MAX_COMPOUND_CHILDREN = 16
#: Bulk density (kg/m^3) of each category's *solid* mesh volume. Containers are modelled as solid
#: or thin-walled meshes by the generators; the values give typical real masses either way after
#: the clip to ``MASS_RANGE_KG`` (a can of ~0.33 l: ~0.35 kg; a ceramic mug ~0.3 kg).
DENSITY_KG_M3 = {
    "bottle": 600.0,
    "bowl": 1800.0,
    "camera": 700.0,
    "can": 800.0,
    "laptop": 900.0,
    "mug": 1800.0,
    "distractor": 600.0,
}
MASS_RANGE_KG = (0.02, 3.0)

# Piece files are written once per shape and process, shared by every world: a generator builds a
# world per scene and reuses shapes from its cache across scenes. Deleted with the shape, or at exit.
_PIECE_FILES: "weakref.WeakKeyDictionary[ShapeInstance, list[str]]" = weakref.WeakKeyDictionary()
_PIECE_DIR: list[str] = []
_PIECE_COUNTER = itertools.count()
# Visual-mesh arguments per mesh hash, and each shape's hash (visual_mesh_args).
_VISUAL_ARGS: dict[str, dict[str, Any]] = {}
_VISUAL_KEYS: "weakref.WeakKeyDictionary[ShapeInstance, str]" = weakref.WeakKeyDictionary()


def _piece_dir() -> str:
    if not _PIECE_DIR:
        _PIECE_DIR.append(tempfile.mkdtemp(prefix="simdata_physics_"))
        atexit.register(shutil.rmtree, _PIECE_DIR[0], True)
    return _PIECE_DIR[0]


def _remove_files(names: list[str]) -> None:
    for name in names:
        try:
            os.remove(name)
        except OSError:
            pass


def shape_piece_files(shape: ShapeInstance) -> list[str]:
    """The OBJ files of ``shape``'s convex pieces (:func:`write_piece_files`), written once per
    shape and process into a private temporary folder."""
    names = _PIECE_FILES.get(shape)
    if names is None:
        names = write_piece_files(shape, _piece_dir(), f"piece{next(_PIECE_COUNTER)}")
        _PIECE_FILES[shape] = names
        weakref.finalize(shape, _remove_files, list(names))
    return names


def visual_mesh_args(shape: ShapeInstance) -> dict[str, Any]:
    """``p.createVisualShape`` mesh arguments of ``shape``'s render mesh (``vertices``,
    ``indices``, ``rgbaColor``: its median face colour), built once per distinct mesh and process.

    pybullet keeps a reference to the vertex and index lists it is given and never releases it
    (the leak of bullet3 issues #2086 / #2898 / #3319): fresh lists per body grow the process by
    about 0.6 MB a can-sized mesh, resets included. The same list objects handed in again cost
    nothing, so one set is kept per mesh, keyed by a hash of its vertices, faces and colours (a
    shape rebuilt from its id reuses the lists of the first build).
    """
    key = _VISUAL_KEYS.get(shape)
    if key is None:
        mesh = shape.mesh
        colors = np.asarray(mesh.visual.face_colors, dtype=np.float64)[:, :4] / 255.0
        rgba = np.median(colors, axis=0)
        h = hashlib.blake2b(digest_size=16)
        for a in (np.ascontiguousarray(mesh.vertices, dtype=np.float64), np.ascontiguousarray(mesh.faces, dtype=np.int64), rgba):
            h.update(a.tobytes())
        key = h.hexdigest()
        _VISUAL_KEYS[shape] = key
        if key not in _VISUAL_ARGS:
            _VISUAL_ARGS[key] = {"vertices": mesh.vertices.tolist(), "indices": mesh.faces.reshape(-1).tolist(),
                                 "rgbaColor": rgba.tolist()}
    return _VISUAL_ARGS[key]


def mass_properties(shape: ShapeInstance, density: float | None = None):
    """Mass (kg), centre of mass (3,) and (3, 3) inertia tensor about it, metric NOCS frame.

    The mass is density x the mesh volume (the convex pieces' volume if the mesh is not
    watertight), clipped to ``MASS_RANGE_KG``; the distribution (centre of mass and inertia) is
    that of the convex pieces, which are closed by construction.
    """
    density = DENSITY_KG_M3.get(shape.category, 600.0) if density is None else density
    s = shape.scale_m
    vols, coms, inertias = [], [], []
    for piece in shape.collision_parts:
        m = piece.copy()
        m.apply_scale(s)
        vol = abs(float(m.volume))
        if vol <= 0:
            continue
        vols.append(vol)
        coms.append(m.center_mass)
        inertias.append(np.asarray(m.moment_inertia) * np.sign(m.volume))  # density 1
    if not vols:
        source = shape.params.get("source_file") if isinstance(shape.params, dict) else None
        raise ValueError(f"{source or 'shape ' + shape.instance_id}: no convex piece has a volume")
    vols = np.array(vols)
    coms = np.array(coms)
    com = (vols[:, None] * coms).sum(0) / vols.sum()
    inertia = np.zeros((3, 3))
    for vol, c, I in zip(vols, coms, inertias):
        d = c - com
        inertia += I + vol * (d @ d * np.eye(3) - np.outer(d, d))  # parallel axis, density 1
    volume = abs(float(shape.mesh.volume)) * s**3 if shape.mesh.is_watertight else vols.sum()
    mass = float(np.clip(density * volume, *MASS_RANGE_KG))
    return mass, com, inertia * (mass / vols.sum())


def write_piece_files(shape: ShapeInstance, folder: str, prefix: str) -> list[str]:
    """One small OBJ per convex piece of ``shape`` (NOCS frame) in ``folder``: pybullet builds its
    compound collision shapes from mesh files (see :func:`convex_body_args`)."""
    names = []
    for k, piece in enumerate(shape.collision_parts):
        name = os.path.join(folder, f"{prefix}_{k}.obj")
        text = "".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in piece.vertices)
        text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in piece.faces)
        atomic_write_text(name, text)
        names.append(name)
    return names


def convex_body_args(client: int, piece_files: list[str], scale: float) -> dict[str, Any]:
    """``p.createMultiBody`` keyword arguments holding every convex piece of an object.

    pybullet keeps at most 16 children in one compound collision shape and silently drops the
    rest, so the first 16 pieces form the base's compound and each further 16 a fixed link of
    negligible mass whose frame coincides with the base's link frame (the pieces' own frame).
    """
    import pybullet as p

    chunks = [piece_files[i:i + MAX_COMPOUND_CHILDREN] for i in range(0, len(piece_files), MAX_COMPOUND_CHILDREN)]
    cols = [p.createCollisionShapeArray(shapeTypes=[p.GEOM_MESH] * len(c), fileNames=c,
                                        meshScales=[[scale] * 3] * len(c), physicsClientId=client)
            for c in chunks]
    args: dict[str, Any] = {"baseCollisionShapeIndex": cols[0]}
    n = len(cols) - 1
    if n:
        args.update(
            linkMasses=[1e-4] * n, linkCollisionShapeIndices=cols[1:], linkVisualShapeIndices=[-1] * n,
            linkPositions=[[0.0, 0.0, 0.0]] * n, linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkParentIndices=[0] * n, linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0.0, 0.0, 1.0]] * n,
        )
    return args


def _as_quat(rotation) -> list[float]:
    """xyzw quaternion of a scipy Rotation, a (3, 3) matrix or an xyzw quaternion (4,)."""
    if isinstance(rotation, Rotation):
        return rotation.as_quat().tolist()
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (3, 3):
        return Rotation.from_matrix(r).as_quat().tolist()
    if r.shape == (4,):
        return (r / np.linalg.norm(r)).tolist()
    raise ValueError(f"rotation must be a scipy Rotation, a (3, 3) matrix or an xyzw quaternion, got shape {r.shape}")


class PhysicsWorld:
    """A pybullet world holding a table and simdata shapes (see the module docstring).

    Args:
        client: an existing pybullet client id to use (it is left connected by :meth:`close`),
            or None for a private ``p.DIRECT`` client (disconnected by :meth:`close`), so worlds
            can run in parallel processes.
        time_step: fixed physics step (s).
        gravity: (3,) m/s^2.
        solver_iterations: pybullet's ``numSolverIterations``.
        deterministic_overlapping_pairs: pybullet's ``deterministicOverlappingPairs`` (contact
            order independent of body history).
    """

    def __init__(
        self,
        client: int | None = None,
        time_step: float = 1.0 / 240.0,
        gravity: Sequence[float] = (0.0, 0.0, -9.81),
        solver_iterations: int = 50,
        deterministic_overlapping_pairs: bool = False,
    ):
        import pybullet as p

        if not (np.isfinite(time_step) and time_step > 0):
            raise ValueError(f"time_step must be a positive number of seconds, got {time_step!r}")
        self.p = p
        self._owns_client = client is None
        self.client = p.connect(p.DIRECT) if client is None else int(client)
        self.time_step = float(time_step)
        self.gravity = tuple(float(g) for g in gravity)
        self.solver_iterations = int(solver_iterations)
        self.deterministic_overlapping_pairs = bool(deterministic_overlapping_pairs)
        self._apply_settings()
        self._clear()

    # ---- life cycle ----------------------------------------------------------------------

    def _apply_settings(self) -> None:
        p, c = self.p, self.client
        p.setGravity(*self.gravity, physicsClientId=c)
        params = {"fixedTimeStep": self.time_step, "numSolverIterations": self.solver_iterations}
        if self.deterministic_overlapping_pairs:
            params["deterministicOverlappingPairs"] = 1
        p.setPhysicsEngineParameter(**params, physicsClientId=c)

    def _clear(self) -> None:
        self.shapes: dict[int, ShapeInstance] = {}
        self._link_to_com: dict[int, np.ndarray] = {}  # body -> (4, 4) T_link_com
        self.tables: list[int] = []
        # (mesh hash, scale) -> visual shape id of this client; resetSimulation frees the shapes
        # and restarts their ids, so the map lives until the next reset.
        self._visual_shapes: dict[tuple[str, float], int] = {}

    def reset(self) -> None:
        """Remove every body (``p.resetSimulation``) and re-apply gravity and engine settings.

        Piece files stay cached (:func:`shape_piece_files`), so re-adding a shape writes nothing;
        so do the visual meshes' arguments (:func:`visual_mesh_args`); the visual shape ids of
        this client are dropped with the shapes pybullet frees.
        """
        self.p.resetSimulation(physicsClientId=self.client)
        self._apply_settings()
        self._clear()

    def close(self) -> None:
        """Disconnect a private client (not one passed in)."""
        if self.client is not None and self._owns_client:
            try:
                self.p.disconnect(physicsClientId=self.client)
            except self.p.error:  # already disconnected
                pass
        self.client = None

    def __enter__(self) -> "PhysicsWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- bodies --------------------------------------------------------------------------

    def add_table(
        self,
        size_m: Sequence[float],
        thickness_m: float,
        top_z_m: float = 0.0,
        friction: float | None = None,
        restitution: float | None = None,
        rgba: Sequence[float] | None = None,
        center_xy: Sequence[float] = (0.0, 0.0),
    ) -> int:
        """A static box of (x, y) extent ``size_m`` whose top face is z = ``top_z_m``.

        ``friction`` / ``restitution`` set its lateral friction and restitution (None: pybullet's
        defaults); ``rgba`` gives it a visual shape (pybullet's own renderers; None: invisible).
        """
        p, c = self.p, self.client
        half = [float(size_m[0]) / 2, float(size_m[1]) / 2, float(thickness_m) / 2]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = -1
        if rgba is not None:
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=c)
        body = p.createMultiBody(
            0.0, col, vis, basePosition=[float(center_xy[0]), float(center_xy[1]), top_z_m - half[2]],
            physicsClientId=c,
        )
        dyn = {}
        if friction is not None:
            dyn["lateralFriction"] = float(friction)
        if restitution is not None:
            dyn["restitution"] = float(restitution)
        if dyn:
            p.changeDynamics(body, -1, **dyn, physicsClientId=c)
        self.tables.append(body)
        return body

    def add_shape(
        self,
        shape: ShapeInstance,
        rotation,
        position: Sequence[float],
        friction: float = 0.6,
        mass: float | None = None,
        rolling_friction: float | None = None,
        spinning_friction: float | None = None,
        restitution: float = 0.1,
        linear_damping: float = 0.1,
        angular_damping: float = 0.3,
        visual: bool = False,
    ) -> int:
        """A dynamic body of ``shape``'s convex pieces with its link (metric NOCS) frame at
        ``(rotation, position)`` in the world.

        Args:
            shape: the instance; its ``collision_parts`` (NOCS frame) are scaled by ``scale_m``.
            rotation: scipy ``Rotation``, (3, 3) matrix or xyzw quaternion (4,) of the NOCS frame.
            position: (3,) world position (m) of the NOCS origin (the box centre).
            friction: lateral friction coefficient.
            mass: kg; None: density x volume (:func:`mass_properties`). The inertia scales with it.
            rolling_friction, spinning_friction: None: ``0.01 * scale_m`` (a ~1.5 mm rolling
                resistance arm for a can: a can on its side rolls a little and stops within a
                scene's settle time instead of rolling off the table).
            restitution, linear_damping, angular_damping: pybullet dynamics.
            visual: also give the body a visual mesh (the render mesh in its median face colour),
                for pybullet's own renderers.

        Returns:
            The pybullet body id.
        """
        p, c = self.p, self.client
        names = shape_piece_files(shape)
        s = shape.scale_m
        body_mass, com, inertia = mass_properties(shape)
        if mass is not None:
            if not (np.isfinite(mass) and mass > 0):
                raise ValueError(f"mass must be a positive number of kg, got {mass!r}")
            inertia = inertia * (float(mass) / body_mass)
            body_mass = float(mass)
        evals, evecs = np.linalg.eigh(inertia)
        if np.linalg.det(evecs) < 0:
            evecs[:, 0] *= -1
        q_inertial = Rotation.from_matrix(evecs).as_quat()
        extra = {}
        if visual:
            extra["baseVisualShapeIndex"] = self._visual_shape(shape)
        body = p.createMultiBody(
            baseMass=body_mass,
            **convex_body_args(c, names, s),
            **extra,
            basePosition=np.asarray(position, dtype=np.float64).tolist(),
            baseOrientation=_as_quat(rotation),
            baseInertialFramePosition=com.tolist(),
            baseInertialFrameOrientation=q_inertial.tolist(),
            physicsClientId=c,
        )
        p.changeDynamics(
            body, -1,
            localInertiaDiagonal=np.maximum(evals, 1e-9).tolist(),
            lateralFriction=float(friction),
            rollingFriction=0.01 * s if rolling_friction is None else float(rolling_friction),
            spinningFriction=0.01 * s if spinning_friction is None else float(spinning_friction),
            restitution=float(restitution),
            linearDamping=float(linear_damping),
            angularDamping=float(angular_damping),
            physicsClientId=c,
        )
        T_link_com = np.eye(4)
        T_link_com[:3, :3] = evecs
        T_link_com[:3, 3] = com
        self.shapes[body] = shape
        self._link_to_com[body] = T_link_com
        return body

    def _visual_shape(self, shape: ShapeInstance) -> int:
        """The visual shape of ``shape``'s render mesh in this client, made once per mesh and
        scale until the next :meth:`reset` and shared by every body of it."""
        args = visual_mesh_args(shape)
        key = (_VISUAL_KEYS[shape], float(shape.scale_m))
        if key not in self._visual_shapes:
            s = key[1]
            self._visual_shapes[key] = self.p.createVisualShape(
                self.p.GEOM_MESH, **args, meshScale=[s, s, s], physicsClientId=self.client)
        return self._visual_shapes[key]

    def remove(self, body: int) -> None:
        self.p.removeBody(body, physicsClientId=self.client)
        self.shapes.pop(body, None)
        self._link_to_com.pop(body, None)
        if body in self.tables:
            self.tables.remove(body)

    def com_frame(self, body: int) -> np.ndarray:
        """(4, 4) pose of the body's inertial frame in its link (metric NOCS) frame."""
        return self._link_to_com[body].copy()

    def object_pose(self, body: int) -> np.ndarray:
        """(4, 4) world pose of a shape body's link frame = the metric NOCS frame of its shape."""
        T_link_com = self._link_to_com[body]  # KeyError for a body not added by add_shape
        pos, quat = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        T_world_com = np.eye(4)
        T_world_com[:3, :3] = Rotation.from_quat(quat).as_matrix()
        T_world_com[:3, 3] = pos
        inv = np.eye(4)
        inv[:3, :3] = T_link_com[:3, :3].T
        inv[:3, 3] = -T_link_com[:3, :3].T @ T_link_com[:3, 3]
        T = T_world_com @ inv
        # Re-orthonormalise: pybullet returns float32-rounded quaternions.
        T[:3, :3] = Rotation.from_matrix(T[:3, :3]).as_matrix()
        return T

    def set_object_pose(self, body: int, T_world_link: np.ndarray, keep_velocity: bool = False) -> None:
        """Teleport a shape body so that its NOCS frame is at the (4, 4) world pose; velocities
        are zeroed unless ``keep_velocity``."""
        T = np.asarray(T_world_link, dtype=np.float64)
        T_com = T @ self._link_to_com[body]
        self.p.resetBasePositionAndOrientation(
            body, T_com[:3, 3].tolist(), Rotation.from_matrix(T_com[:3, :3]).as_quat().tolist(),
            physicsClientId=self.client,
        )
        if not keep_velocity:
            self.p.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=self.client)

    def translate(self, body: int, delta_m: Sequence[float]) -> None:
        """Move a body by ``delta_m`` (3,) in the world, orientation and velocities kept."""
        pos, quat = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        new = [pos[0] + float(delta_m[0]), pos[1] + float(delta_m[1]), pos[2] + float(delta_m[2])]
        self.p.resetBasePositionAndOrientation(body, new, quat, physicsClientId=self.client)

    def base_state(self, body: int):
        """pybullet's raw (position, xyzw quaternion) of the body's inertial frame, e.g. to undo a
        move exactly with :meth:`restore_base_state`."""
        return self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)

    def restore_base_state(self, body: int, state) -> None:
        pos, quat = state
        self.p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)

    def world_vertices(self, body: int) -> np.ndarray:
        """(V, 3) metric render-mesh vertices of a shape body in the world."""
        shape = self.shapes[body]
        T = self.object_pose(body)
        return shape.mesh.vertices * shape.scale_m @ T[:3, :3].T + T[:3, 3]

    # ---- simulation ----------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        for _ in range(int(n)):
            self.p.stepSimulation(physicsClientId=self.client)

    def speeds(self, body: int) -> tuple[float, float]:
        """(linear m/s, angular rad/s) speed of the body's centre of mass."""
        lin, ang = self.p.getBaseVelocity(body, physicsClientId=self.client)
        return float(np.linalg.norm(lin)), float(np.linalg.norm(ang))

    def at_rest(self, body: int, linear_tol: float = 0.005, angular_tol: float = 0.05) -> bool:
        lin, ang = self.speeds(body)
        return lin < linear_tol and ang < angular_tol

    def settle(self, min_s: float, max_s: float, bodies: Iterable[int] | None = None) -> float:
        """Step until every body (default: every shape body) is at rest, after at least ``min_s``
        and at most ``max_s`` simulated seconds (checked every 50 ms); returns simulated seconds."""
        chunk = max(1, int(round(0.05 / self.time_step)))
        steps = 0
        while True:
            self.step(chunk)
            steps += chunk
            t = steps * self.time_step
            watched = self.shapes if bodies is None else bodies
            if t >= max_s or (t >= min_s and all(self.at_rest(b) for b in watched)):
                return t

    def min_distance(self, a: int, b: int, distance: float = 0.0) -> float:
        """Signed closest distance (m) between two bodies (negative: penetration), capped at
        ``distance`` (pairs farther apart than that report ``distance``)."""
        pts = self.p.getClosestPoints(a, b, distance, physicsClientId=self.client)
        return min((pt[8] for pt in pts), default=distance)

    def in_contact(self, a: int, b: int, margin_m: float = 0.0) -> bool:
        """True if the bodies touch or come within ``margin_m`` of each other."""
        return bool(self.p.getClosestPoints(a, b, margin_m, physicsClientId=self.client))


def sample_hemisphere_pose(
    rng: np.random.Generator,
    centre: Sequence[float],
    distance_m: tuple[float, float],
    elevation_deg: tuple[float, float],
    azimuth_deg: tuple[float, float] | None = None,
    lookat_jitter_m: float | None = None,
    roll_deg: float | None = None,
    min_target_z_m: float | None = None,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """One OpenCV camera-to-world pose (4, 4) on a hemisphere around ``centre`` (world, z up).

    Draws, in this order: the look-at jitter (uniform in a ball of radius ``lookat_jitter_m``;
    skipped when None), the azimuth (uniform in ``azimuth_deg``; None: [0, 2 pi) radians), the
    elevation above the xy-plane (``elevation_deg``), the distance (``distance_m``) and the roll
    about the viewing axis (uniform in +-``roll_deg``; skipped when None). The look-at point's z
    is raised to ``min_target_z_m`` if given (after the jitter).
    """
    target = np.array(centre, dtype=np.float64).reshape(3)
    if lookat_jitter_m is not None:
        jitter = rng.normal(size=3)
        jitter *= lookat_jitter_m * rng.uniform() ** (1 / 3) / max(np.linalg.norm(jitter), 1e-12)
        target = target + jitter
    if min_target_z_m is not None:
        target[2] = max(target[2], min_target_z_m)
    if azimuth_deg is None:
        azimuth = rng.uniform(0, 2 * np.pi)
    else:
        azimuth = np.deg2rad(rng.uniform(*azimuth_deg))
    elevation = np.deg2rad(rng.uniform(*elevation_deg))
    distance = rng.uniform(*distance_m)
    direction = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    eye = target + distance * direction
    roll = 0.0 if roll_deg is None else np.deg2rad(rng.uniform(-roll_deg, roll_deg))
    return look_at(eye, target, up=up, roll_rad=roll)
