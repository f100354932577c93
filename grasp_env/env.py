"""``CategoryGraspEnv``: a Franka Panda grasping simdata objects on a table, seen by an RGB-D camera.

World frame: z up, metres, the table's top face is z = 0 and centred at the origin (simdata.scene's
frame); the Panda stands on the table at ``robot.DEFAULT_BASE_POSITION`` (x = -0.5), the objects lie
within ``placement_radius_m`` of the origin, the camera looks at them from the side opposite the
robot. An object's pose maps its metric NOCS frame (box-centred, y up) to the world:
``p_world = R @ (scale_m * c) + t``.

One episode: :func:`simdata.scene.sample_scene` draws test-split objects and settles them; the
environment rebuilds them in its own pybullet client (DIRECT) next to the robot (each object a
compound of its convex ``collision_parts`` with ``meshScale = scale_m``, mass = density x volume),
settles again, renders the camera frame with :class:`simdata.render.Renderer` and picks a target.
The motions an action asks for run in :class:`grasp_env.execution.GraspExecutor` (``env.executor``).

The spaces, rewards, episode ends and info keys: :class:`CategoryGraspEnv`.
"""
from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pybullet as p
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from grasp_env import robot as robot_mod
from grasp_env.execution import FAILURE_REASONS, GraspExecutor
from grasp_env.robot import MAX_OPENING_M, ExecutionParams, Panda
from simdata import categories as categories_mod
from simdata.camera import CAMERA25_K, scale_intrinsics
from simdata.noise import add_depth_noise
from simdata.physics import PhysicsWorld, sample_hemisphere_pose
from simdata.scene import MAX_INSTANCES, Scene, SceneConfig, SceneObject, sample_scene
from simdata.utils.checks import check_bool, check_integer, check_number, check_pair

CONTROL_MODES = ("grasp", "grasp_normalised", "ee_delta")
#: What counts as success: lifting the target ("instance"), or any object of the target's category
#: ("category": the task names only a category, as ``rollout.py --masks detect`` runs it).
TASKS = ("instance", "category")
#: The target pixel stands at least this high above the table top (a segmenter's table threshold
#: is under 1 cm; a cavity's floor is a few millimetres up).
TARGET_PIXEL_MIN_HEIGHT_M = 0.02
#: Workspace of the grasp position (world, metres): the table around the objects, from its top face
#: up (a grasp frame below it would put the fingertips into the table).
WORKSPACE_LOW = np.array([-0.45, -0.45, 0.0])
WORKSPACE_HIGH = np.array([0.45, 0.45, 0.6])
#: Bounds of the observation's poses: camera and hand positions within this distance of the table
#: centre (m; the camera stands at most 5 m from the objects, the hand within the Panda's reach).
POSITION_BOUND_M = 6.0
#: The third-person view of :meth:`CategoryGraspEnv.render`: eye and look-at point (world, m).
VIEW_EYE = (0.55, -1.05, 0.75)
VIEW_TARGET = (-0.12, 0.0, 0.12)


def normalised_to_grasp(action) -> np.ndarray:
    """The grasp action ``[x, y, z, qx, qy, qz, qw, opening_m]`` of a normalised one
    ``[x, y, z, rx, ry, rz, opening]`` in [-1, 1]: x, y, z mapped linearly onto the workspace
    (``WORKSPACE_LOW`` .. ``WORKSPACE_HIGH``), ``pi * (rx, ry, rz)`` the grasp frame's rotation as
    an axis-angle vector (world), the opening mapped onto 0 .. ``MAX_OPENING_M``."""
    a = np.asarray(action, dtype=np.float64)
    pos = WORKSPACE_LOW + (a[:3] + 1.0) / 2.0 * (WORKSPACE_HIGH - WORKSPACE_LOW)
    quat = Rotation.from_rotvec(np.pi * a[3:6]).as_quat()
    return np.concatenate([pos, quat, [(a[6] + 1.0) / 2.0 * MAX_OPENING_M]])


def grasp_to_normalised(action) -> np.ndarray:
    """The normalised action (float32, in [-1, 1]) of a grasp action: the inverse of
    :func:`normalised_to_grasp` (the rotation's angle taken in [0, pi])."""
    a = np.asarray(action, dtype=np.float64)
    pos = 2.0 * (a[:3] - WORKSPACE_LOW) / (WORKSPACE_HIGH - WORKSPACE_LOW) - 1.0
    rotvec = Rotation.from_quat(a[3:7] / np.linalg.norm(a[3:7])).as_rotvec() / np.pi
    out = np.concatenate([pos, rotvec, [2.0 * a[7] / MAX_OPENING_M - 1.0]])
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def _touches_border(instance: np.ndarray, instance_id: int) -> bool:
    """Whether the pixels of ``instance_id`` in the instance image reach its outermost rows or columns."""
    m = instance == instance_id
    return bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


class CategoryGraspEnv(gym.Env):
    """Grasp a target object of a NOCS category with a Panda (frames: the module docstring).

    ## Action Space

    ``control_mode="grasp"`` (default): one action is one grasp, ``Box((8,), float32)``
    ``[x, y, z, qx, qy, qz, qw, opening_m]``: the grasp frame (link 11: z = approach, y = closing
    axis) in the world, x, y in [-0.45, 0.45] m, z in [0, 0.6] m (``WORKSPACE_LOW`` ..
    ``WORKSPACE_HIGH``), a quaternion (x, y, z, w; normalised by the env, not near zero) and the
    pre-grasp finger gap in [0, 0.08] m. A step runs: joint-space move to a pre-grasp pose
    ``pregrasp_offset_m`` back along the approach axis, straight-line approach, close, lift by
    ``lift_height_m``, hold ``hold_time_s`` (:class:`grasp_env.execution.GraspExecutor`).

    ``control_mode="grasp_normalised"``: the same grasp as ``Box(-1, 1, (7,), float32)``
    ``[x, y, z, rx, ry, rz, opening]``: x, y, z mapped linearly onto the workspace, ``pi * (rx,
    ry, rz)`` the grasp frame's rotation as an axis-angle vector (world), the opening mapped onto
    [0, 0.08] m (:func:`normalised_to_grasp`; :func:`grasp_to_normalised` converts a planner's grasp).

    ``control_mode="ee_delta"``: ``Box(-1, 1, (7,), float32)`` ``[dx, dy, dz, rx, ry, rz, grip]``:
    a grasp-frame translation of up to ``ee_step_m`` (2 cm) and rotation (world axis-angle) of up to
    ``ee_rot_step_rad`` (0.1 rad) per 0.1 s step, and the finger gap (-1 closed, +1 open 8 cm).

    ## Observation Space

    A ``Dict``, every bound finite: ``rgb`` (H, W, 3) uint8; ``depth_mm`` (H, W) uint16 (0 = no
    depth; as an RGB-D sensor measures it, :func:`simdata.noise.add_depth_noise`, the noise of the
    generated training data, unless ``depth_noise=False``); ``mask`` (H, W) uint8 instance ids (0 =
    table/background; privileged: a robot has none); ``K`` (3, 3) intrinsics; ``camera_pose`` (4, 4)
    OpenCV camera -> world (translation within ``POSITION_BOUND_M``); ``target_id`` Discrete(19);
    ``target_class_id`` Discrete(7) (1..6); ``target_pixel`` (2,) int64 (u, v) inside the target
    (the pixel farthest from the border of its part at least 2 cm above the table, so never a
    cavity's floor: how a person points at it); ``gripper_pose`` (7,)
    position (within ``POSITION_BOUND_M``) + xyzw quaternion; ``gripper_opening_m`` (1,) in [0, 0.09].

    ## Rewards

    1.0 on the step that succeeds, else 0.0. Success: the target's centre of mass ends at least
    ``success_height_m`` above its resting height and stays so, held by both fingers, for
    ``hold_time_s`` of simulated time (in ee_delta mode: held and lifted over consecutive steps).

    ## Episode End

    Terminated on success or a physics blow-up (``info["physics_error"]``). Grasp modes: a failed
    attempt of any kind is followed by the next of ``max_attempts`` (the arm back home); the last
    one ends the episode (terminated when unreachable, else truncated). Arm links touching the
    table, a non-target object, or the target with anything but the fingers abort the motion
    ("collision"); an IK residual above tolerance aborts before moving ("unreachable"). ee_delta
    mode: truncated after ``max_episode_steps`` steps (or gymnasium's ``TimeLimit``).

    ## Info

    ``objects`` (ground truth of every object: ``instance_id``, ``category``, ``class_id``,
    ``pose_world`` (4, 4), ``size_m`` (3,), ``scale_m``), ``target_id``, ``target_category``,
    ``robot_base_position``, ``table_top_z_m``, ``execution`` (:class:`grasp_env.robot.ExecutionParams`,
    what a planner must plan for) and, after a step, the outcome: ``success``, ``failure_reason``
    (None or one of ``FAILURE_REASONS``: missed, slipped, collision, unreachable, physics),
    ``physics_error``, ``collision_with``, ``lift_height_m``, ``max_lift_height_m``,
    ``finger_contacts``, ``ik_error_m``, ``held_s`` and (grasp modes) ``attempt``.

    ## Arguments

    Args:
        categories: category names the objects are drawn from (``simdata.categories.NAMES``).
        num_objects: (min, max) category objects per scene (1..6); the target is one of them.
        num_distractors: (min, max) class-0 distractors.
        split: simdata instance split (the estimator was trained on others: default ``"test"``).
        instances_per_category: objects come from seeds 0..N-1 of their category in the split.
        image_width, image_height: camera image size; the intrinsics are CAMERA25's scaled to it.
        render_mode: None, ``"rgb_array"`` (:meth:`render` returns the third-person view now, an
            (render_height, render_width, 3) uint8 image) or ``"rgb_array_list"`` (the views since
            the last reset or render: one every ``1 / render_fps`` s of simulated time during the
            motions, so a grasp step yields its whole motion). The view needs pybullet visual
            meshes, built once per mesh (``simdata.physics``), so memory stays flat over episodes
            with it too.
        render_width, render_height: size of the third-person view.
        control_mode: ``"grasp"``, ``"grasp_normalised"`` or ``"ee_delta"`` (Action Space).
        max_attempts: grasp mode: grasps per episode before it is truncated.
        max_episode_steps: ee_delta mode: steps before the episode is truncated, when the class
            is built directly. ``gymnasium.make(..., max_episode_steps=N)`` takes the keyword for
            gymnasium's own ``TimeLimit`` wrapper (truncation after N steps; this limit stays 200).
            With either limit a truncated episode reads why it failed: in ee_delta mode every step's
            ``info["failure_reason"]`` is what the episode has failed by if it ends there
            (``"slipped"`` once the object rose above 1 cm, else ``"missed"``; ``None`` on success).
        placement_radius_m: objects are released within this distance of the table centre.
        p_upright: probability that an object is dropped upright (else a random orientation).
        camera_distance_m, camera_elevation_deg, camera_azimuth_deg: camera placement ranges
            around the objects' centre (azimuth 0 = looking from +x toward the robot).
        pregrasp_offset_m, lift_height_m, success_height_m, hold_time_s: grasp execution.
        ik_tolerance_m, ik_tolerance_rad: largest IK residual of a reachable grasp.
        time_step_s: physics step; ``shadows``: render shadows in the camera image.
        min_target_fraction: the target covers at least this fraction of the image (0.2 % is
            614 pixels at 640 x 480): the camera is resampled, and the target drawn among the
            objects it sees, until one does (10 tries; then the most visible object).
        target_in_view: also require the target's mask not to touch the image border (no part
            of it cut off by the frame), as a robot that turns its camera toward the object it is
            about to grasp sees it; the camera is resampled until one does (the default's 10
            tries, then 20 aimed at a random candidate; then the default rule's first choice).
            Off by default: a large laptop framed with the others is then often cut off, and its
            pose is estimated from part of it.
        task: ``"instance"``: success is lifting the target; ``"category"``: lifting any object of
            the target's category (the task names a category, not an object: the fingers may touch
            each of them, and the one held is ``info["grasped_id"]``).
        graspable_targets: offer only targets on which :class:`grasp_env.planner.GraspPlanner`
            finds a feasible grasp from the true pose (reachable, fits the hand, no collision);
            a scene without one is resampled (5 tries). Objects that settled where no grasp of
            the Panda reaches them (an upside-down bowl, a tin wider than the hand, a far
            object) are obstacles then, never targets, so the benchmark measures the pose.
        meshes: a folder of your own meshes (``DIR/<category>/<name>.obj`` ..., see
            :mod:`simdata.meshes`): targets and objects are drawn from it instead of simdata's
            procedural shapes. ``mix="procedural:P"`` draws each object procedurally with
            probability P.
        depth_noise: the depth image as a structured-light RGB-D sensor measures it (axial and
            lateral noise, quantisation, dropouts at grazing angles, holes, flying pixels:
            :func:`simdata.noise.add_depth_noise` with its defaults, the model of the generated
            training data), drawn from a stream of the episode's seed; False: the exact rendered
            depth. A pose estimator trained on sensor-like depth misjudges exact depth (silhouettes
            a real sensor loses at grazing angles are all there), so the default is the sensor.
    """

    metadata = {"render_modes": ["rgb_array", "rgb_array_list"], "render_fps": 10}

    def __init__(
        self,
        categories: tuple[str, ...] | str = ("can",),
        num_objects: tuple[int, int] = (1, 1),
        num_distractors: tuple[int, int] = (0, 0),
        split: str = "test",
        instances_per_category: int = 50,
        image_width: int = 640,
        image_height: int = 480,
        render_mode: str | None = None,
        control_mode: str = "grasp",
        render_width: int = 320,
        render_height: int = 240,
        max_attempts: int = 1,
        max_episode_steps: int = 200,
        placement_radius_m: float = 0.12,
        p_upright: float = 0.8,
        camera_distance_m: tuple[float, float] = (0.6, 0.85),
        camera_elevation_deg: tuple[float, float] = (40.0, 65.0),
        camera_azimuth_deg: tuple[float, float] = (-45.0, 45.0),
        pregrasp_offset_m: float = 0.10,
        lift_height_m: float = 0.20,
        success_height_m: float = 0.10,
        hold_time_s: float = 1.0,
        ik_tolerance_m: float = 0.01,
        ik_tolerance_rad: float = 0.1,
        time_step_s: float = 1.0 / 240.0,
        shadows: bool = False,
        min_target_fraction: float = 0.002,
        graspable_targets: bool = True,
        meshes: str | None = None,
        mix: str | None = None,
        depth_noise: bool = True,
        target_in_view: bool = False,
        task: str = "instance",
    ):
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if control_mode not in CONTROL_MODES:
            raise ValueError(f"control_mode must be one of {CONTROL_MODES}, got {control_mode!r}")
        for name, v in (("max_attempts", max_attempts), ("max_episode_steps", max_episode_steps)):
            check_integer(v, name, lo=1)
        # validates each parameter (positive, lift >= success height) with a message naming it
        self.execution = ExecutionParams(pregrasp_offset_m=pregrasp_offset_m, lift_height_m=lift_height_m,
                                         success_height_m=success_height_m, hold_time_s=hold_time_s,
                                         ik_tolerance_m=ik_tolerance_m, ik_tolerance_rad=ik_tolerance_rad)
        if not 0.0 <= min_target_fraction < 1.0:
            raise ValueError(f"min_target_fraction must be in [0, 1), got {min_target_fraction!r}")
        self.depth_noise = check_bool(depth_noise, "depth_noise")
        self.target_in_view = check_bool(target_in_view, "target_in_view")
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        self.task = task
        shadows = check_bool(shadows, "shadows")
        graspable_targets = check_bool(graspable_targets, "graspable_targets")
        # the image size is checked (an integer >= 1 each) before anything is computed from it
        image_width = check_integer(image_width, "image_width", 1)
        image_height = check_integer(image_height, "image_height", 1)
        self.render_mode = render_mode
        self.render_width = check_integer(render_width, "render_width", 16)
        self.render_height = check_integer(render_height, "render_height", 16)
        self._frames: list[np.ndarray] = []
        self.min_target_pixels = int(np.ceil(min_target_fraction * image_width * image_height))
        self.control_mode = control_mode
        self.max_attempts = int(max_attempts)
        self.max_episode_steps = int(max_episode_steps)
        K = scale_intrinsics(CAMERA25_K, image_width / 640.0, image_height / 480.0)
        # SceneConfig validates categories, counts and image size with clear errors.
        self.scene_config = SceneConfig(
            categories=categories, num_objects=num_objects, num_distractors=num_distractors,
            instances_per_category=instances_per_category, distractor_pool=max(instances_per_category, 1),
            p_upright=p_upright, placement_radius_m=placement_radius_m, table_size_m=(1.2, 1.6),
            image_width=image_width, image_height=image_height,
            intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), shadows=shadows, meshes=meshes, mix=mix,
        )
        if split not in ("train", "val", "test"):
            raise ValueError(f"split must be train, val or test, got {split!r}")
        self.split = split
        self.K = self.scene_config.K
        self.width, self.height = image_width, image_height
        # a camera above the table, looking down at the objects from in front of them
        self.camera_distance_m = check_pair(camera_distance_m, "camera_distance_m", 0.1, 5.0)
        self.camera_elevation_deg = check_pair(camera_elevation_deg, "camera_elevation_deg", 1.0, 90.0)
        self.camera_azimuth_deg = check_pair(camera_azimuth_deg, "camera_azimuth_deg", -180.0, 180.0)
        self.dt = check_number(time_step_s, "time_step_s", 0.0, 0.05, lo_open=True)
        self.ee_step_m = 0.02
        self.ee_rot_step_rad = 0.1
        self.robot_base_position = np.array(robot_mod.DEFAULT_BASE_POSITION, dtype=np.float64)

        self.action_space, self.observation_space = self._spaces()

        self._client: int | None = None
        self._world: PhysicsWorld | None = None
        self._renderer = None
        self._shape_cache: dict = {}
        self._scene: Scene | None = None
        self.robot: Panda | None = None
        self.executor: GraspExecutor | None = None  # the grasp execution of the current episode
        self._planner = None  # ground-truth feasibility of targets (graspable_targets)
        self.graspable_targets = graspable_targets

    def _spaces(self) -> tuple[spaces.Box, spaces.Dict]:
        """The action space of the control mode and the observation space (class docstring)."""
        if self.control_mode == "grasp":
            low = np.concatenate([WORKSPACE_LOW, -np.ones(4), [0.0]]).astype(np.float32)
            high = np.concatenate([WORKSPACE_HIGH, np.ones(4), [MAX_OPENING_M]]).astype(np.float32)
            action = spaces.Box(low=low, high=high, dtype=np.float32)
        else:
            action = spaces.Box(-1.0, 1.0, (7,), np.float32)
        H, W = self.height, self.width
        b = POSITION_BOUND_M
        pose_low = np.concatenate([-b * np.ones(3), -np.ones(4)])
        camera_low, camera_high = -np.ones((4, 4)), np.ones((4, 4))
        camera_low[:3, 3], camera_high[:3, 3] = -b, b
        observation = spaces.Dict({
            "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
            "depth_mm": spaces.Box(0, 65535, (H, W), np.uint16),
            "mask": spaces.Box(0, 255, (H, W), np.uint8),
            "K": spaces.Box(0.0, 100.0 * max(H, W), (3, 3), np.float64),
            "camera_pose": spaces.Box(camera_low, camera_high, (4, 4), np.float64),
            "target_id": spaces.Discrete(MAX_INSTANCES + 1),
            "target_class_id": spaces.Discrete(categories_mod.NUM_CATEGORIES + 1),
            "target_pixel": spaces.Box(np.zeros(2, np.int64), np.array([W - 1, H - 1], np.int64), (2,), np.int64),
            "gripper_pose": spaces.Box(pose_low, -pose_low, (7,), np.float64),
            "gripper_opening_m": spaces.Box(0.0, MAX_OPENING_M + 0.01, (1,), np.float64),
        })
        return action, observation

    # ---------------------------------------------------------------------------------------
    # Episode
    # ---------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Sample and settle a new scene; returns (observation, info).

        ``info["objects"]`` holds each object's ground truth (instance id, category, class id,
        ``pose_world`` (4, 4), ``size_m`` (3,), ``scale_m``) for privileged policies.
        """
        super().reset(seed=seed)
        rng = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        # the sensor's noise draws from its own stream (drawn after the scene's, so that switching
        # depth_noise leaves every scene, camera and target as it was)
        self._noise_rng = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        # simdata places objects that do not fit within placement_radius_m farther out (large
        # laptops, crowded scenes): the target must lie within reach, the others are obstacles.
        radius = self.scene_config.placement_radius_m + 0.08

        def reachable(objs):
            return [o for o in objs if o.class_id != 0 and np.linalg.norm(o.pose_world[:2, 3]) <= radius]

        for attempt in range(5):
            for _ in range(10):
                scene = sample_scene(rng, self.split, self.scene_config, self._shape_cache)
                if reachable(scene.objects):
                    break
            self._build_sim(scene, rng)
            # Targets are category objects, never distractors, and the camera must see them.
            candidates = reachable(self._scene.objects) or [o for o in self._scene.objects if o.class_id != 0]
            if not self.graspable_targets:
                break
            graspable = [o for o in candidates if self._graspable(o)]
            if graspable or attempt == 4:
                candidates = graspable or candidates
                break
        chosen, fallback = None, None  # fallback: (pixels, camera, frame, target) of the most visible
        partial = None  # target_in_view: the first choice the default rule would have made
        for attempt in range(30 if self.target_in_view else 10):
            # target_in_view, after the default's 10 tries: aim at one of the candidates instead
            aim = candidates[int(rng.integers(len(candidates)))] if attempt >= 10 else None
            camera = self._sample_camera(rng, aim)
            if not any(self._may_see(camera, o) for o in candidates):
                continue  # no candidate can cover min_target_pixels from here: skip the render
            frame = self._render(camera)
            pixels = np.bincount(frame.instance.ravel(), minlength=256)
            seen = [o for o in candidates if pixels[o.instance_id] >= self.min_target_pixels]
            if seen and self.target_in_view:
                whole = [o for o in seen if not _touches_border(frame.instance, o.instance_id)]
                if not whole:
                    partial = partial or (camera, frame, seen[int(rng.integers(len(seen)))])
                    continue
                seen = whole
            if seen:
                chosen = (camera, frame, seen[int(rng.integers(len(seen)))])
                break
            most = max(candidates, key=lambda o: pixels[o.instance_id])
            if fallback is None or pixels[most.instance_id] > fallback[0]:
                fallback = (pixels[most.instance_id], camera, frame, most)
        chosen = chosen or partial
        if chosen is None and fallback is None:  # every camera hopeless: the last one, as it is
            frame = self._render(camera)
            pixels = np.bincount(frame.instance.ravel(), minlength=256)
            fallback = (0, camera, frame, max(candidates, key=lambda o: pixels[o.instance_id]))
        self._camera_pose, frame, self.target = chosen or fallback[1:]
        self.executor = GraspExecutor(self._client, self.robot, self._table, self._bodies,
                                      self._bodies[self.target.instance_id], self.execution, self.dt,
                                      float(self._scene.support.top_z_m),
                                      on_frame=self._record_frame if self.render_mode == "rgb_array_list" else None,
                                      frame_every_s=1.0 / self.metadata["render_fps"],
                                      alternatives=[self._bodies[o.instance_id] for o in self._scene.objects
                                                    if o.class_id == self.target.class_id
                                                    and o.instance_id != self.target.instance_id]
                                      if self.task == "category" else ())
        self._frames = []
        self._record_frame()
        self._last_target_pixel = np.zeros(2, dtype=np.int64)
        self._attempts = 0
        self._steps = 0
        self._held_s = 0.0
        self._max_lift = 0.0
        obs = self._observe(frame)
        return obs, self._info({})

    def step(self, action):
        if self._client is None:
            raise RuntimeError("call reset() before step()")
        action = self._check_action(action)
        if self.control_mode == "grasp":
            return self._step_grasp(action)
        if self.control_mode == "grasp_normalised":
            return self._step_grasp(normalised_to_grasp(action))
        return self._step_delta(action)

    def close(self):
        if self._planner is not None:
            self._planner.close()
            self._planner = None
        if self._world is not None:
            self._world.close()
            self._world, self._client = None, None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def render(self):
        """The third-person view of robot and objects (pybullet's TinyRenderer, from ``VIEW_EYE``):
        ``"rgb_array"``: the view now, (render_height, render_width, 3) uint8; ``"rgb_array_list"``:
        the views since the last reset or render, the motion's included (then cleared); None
        without a render mode.

        The observation's camera images come from simdata's renderer, which draws no robot;
        this view is for people watching the robot.
        """
        if self.render_mode is None:
            return None
        if self._client is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "rgb_array":
            return self._view()
        frames, self._frames = self._frames, []
        return frames

    def _view(self) -> np.ndarray:
        w, h = self.render_width, self.render_height
        view = p.computeViewMatrix(list(VIEW_EYE), list(VIEW_TARGET), [0.0, 0.0, 1.0])
        proj = p.computeProjectionMatrixFOV(50.0, w / h, 0.05, 5.0)
        img = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self._client)
        return np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()

    def _record_frame(self) -> None:
        if self.render_mode == "rgb_array_list":
            self._frames.append(self._view())

    # ---------------------------------------------------------------------------------------
    # Ground truth, for privileged policies and evaluation
    # ---------------------------------------------------------------------------------------

    def object_states(self) -> list[dict]:
        """Current ground truth of every object (world frame, metric NOCS box frame)."""
        out = []
        for obj in self._scene.objects:
            out.append({
                "instance_id": obj.instance_id,
                "category": obj.shape.category,
                "class_id": obj.class_id,
                "pose_world": self._pose(self._bodies[obj.instance_id]),
                "size_m": np.asarray(obj.shape.size_m, dtype=np.float64).copy(),
                "scale_m": float(obj.shape.scale_m),
            })
        return out

    @property
    def physics_client(self) -> int | None:
        """The pybullet client id of the simulation (None before the first reset)."""
        return self._client

    @property
    def target_planner(self):
        """The :class:`grasp_env.planner.GraspPlanner` that checks targets (``graspable_targets``);
        None before the first check."""
        return self._planner

    def body_of(self, instance_id: int) -> int:
        """pybullet body id of the object with instance id ``instance_id``."""
        if instance_id not in self._bodies:
            raise ValueError(f"instance_id {instance_id!r} not in the scene: {sorted(self._bodies)}")
        return self._bodies[instance_id]

    @property
    def scene(self) -> Scene:
        """The current scene with the objects' current poses (e.g. to render more views)."""
        return self._scene

    # ---------------------------------------------------------------------------------------
    # Simulation set-up
    # ---------------------------------------------------------------------------------------

    def _build_sim(self, scene: Scene, rng: np.random.Generator) -> None:
        if self._world is None:
            self._world = PhysicsWorld(time_step=self.dt, solver_iterations=100, deterministic_overlapping_pairs=True)
            self._client = self._world.client
        # A fresh simulation every episode: pybullet's state (contact caches, ids) never carries
        # over, so a seed reproduces an episode exactly.
        self._world.reset()
        sup = scene.support
        self._table = self._world.add_table(sup.size_m, sup.thickness_m, sup.top_z_m, friction=sup.friction,
                                            rgba=list(sup.color) + [1.0])
        self.robot = Panda(self._client, self.robot_base_position)
        self._bodies: dict[int, int] = {}
        for obj in scene.objects:
            friction = float(rng.uniform(0.5, 0.9))
            T = obj.pose_world
            # The environment's contact dynamics (lighter damping than the scene sampler's).
            self._bodies[obj.instance_id] = self._world.add_shape(
                obj.shape, T[:3, :3], T[:3, 3], friction=friction, spinning_friction=0.002, rolling_friction=0.0005,
                restitution=0.05, linear_damping=0.04, angular_damping=0.1, visual=self.render_mode is not None)
        self._world.step(int(round(0.4 / self.dt)))
        objects = [SceneObject(o.shape, o.instance_id, self._pose(self._bodies[o.instance_id]))
                   for o in scene.objects]
        self._scene = replace(scene, objects=objects)

    def _pose(self, body: int) -> np.ndarray:
        """(4, 4) world pose of the body's metric NOCS frame."""
        return self._world.object_pose(body)

    def _graspable(self, obj: SceneObject) -> bool:
        """Whether the planner finds a feasible grasp on ``obj`` from its true pose and size (IK at
        the pre-grasp and grasp poses, no collision of the hand's path with the other objects' boxes)."""
        from grasp_env.planner import GraspPlanner

        top = float(self._scene.support.top_z_m)
        if self._planner is None or self._planner.table_top_z_m != top:
            if self._planner is not None:
                self._planner.close()
            self._planner = GraspPlanner(self.robot_base_position, top, self.execution)
        boxes = {o.instance_id: (self._pose(self._bodies[o.instance_id]), np.asarray(o.shape.size_m))
                 for o in self._scene.objects}
        T, size = boxes[obj.instance_id]
        obstacles = [(P[:3, :3], P[:3, 3], sz) for iid, (P, sz) in boxes.items() if iid != obj.instance_id]
        return self._planner.plan(obj.shape.category, T[:3, :3], T[:3, 3], size, obstacles).grasp is not None

    def _may_see(self, camera_pose: np.ndarray, obj: SceneObject) -> bool:
        """Upper bound test: the object's box, projected, can cover ``min_target_pixels`` of the
        image (occlusion ignored; only the render says what is seen)."""
        T = np.linalg.inv(camera_pose) @ self._pose(self._bodies[obj.instance_id])
        half = np.asarray(obj.shape.size_m) / 2
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
        pts = corners @ T[:3, :3].T + T[:3, 3]
        if np.any(pts[:, 2] <= 0.01):
            return True  # partly behind the camera: let the render decide
        uv = pts[:, :2] / pts[:, 2:] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
        lo = np.clip(uv.min(0), 0, [self.width, self.height])
        hi = np.clip(uv.max(0), 0, [self.width, self.height])
        return float(np.prod(hi - lo)) >= self.min_target_pixels

    def _sample_camera(self, rng: np.random.Generator, aim: SceneObject | None = None) -> np.ndarray:
        """A camera looking at the objects' centre, or at object ``aim``'s."""
        if aim is None:
            lo, hi = self._scene.objects_bounds()
            centre = (lo + hi) / 2
        else:
            centre = self._pose(self._bodies[aim.instance_id])[:3, 3]
        return sample_hemisphere_pose(rng, centre, self.camera_distance_m, self.camera_elevation_deg,
                                      self.camera_azimuth_deg, min_target_z_m=0.0)

    # ---------------------------------------------------------------------------------------
    # Observation
    # ---------------------------------------------------------------------------------------

    def _render(self, camera_pose: np.ndarray):
        """Render the scene as the physics has it now from ``camera_pose``."""
        if self._renderer is None:
            from simdata.render import Renderer  # OSMesa context: created once per environment

            self._renderer = Renderer(self.width, self.height, self.K)
        objects = [SceneObject(o.shape, o.instance_id, self._pose(self._bodies[o.instance_id]))
                   for o in self._scene.objects]
        self._scene = replace(self._scene, objects=objects)
        return self._renderer.render(self._scene, camera_pose)

    def _observe(self, frame=None) -> dict:
        """The observation; ``frame``: an already rendered frame of the current state."""
        if frame is None:
            frame = self._render(self._camera_pose)
        depth_m = add_depth_noise(frame.depth_m, self.K, self._noise_rng) if self.depth_noise else frame.depth_m
        depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
        pos, quat = self.robot.grasp_pose()
        return {
            "rgb": frame.color,
            "depth_mm": depth_mm,
            "mask": frame.instance.astype(np.uint8),
            "K": self.K.copy(),
            "camera_pose": self._camera_pose.copy(),
            "target_id": int(self.target.instance_id),
            "target_class_id": int(self.target.class_id),
            "target_pixel": self._target_pixel(frame.instance, frame.depth_m),
            "gripper_pose": np.concatenate([np.clip(pos, -POSITION_BOUND_M, POSITION_BOUND_M), quat]),
            "gripper_opening_m": np.array([min(max(self.robot.opening(), 0.0), MAX_OPENING_M)]),
        }

    def _target_pixel(self, instance: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """(u, v) of the target pixel farthest from the border of the target's part that stands at
        least ``TARGET_PIXEL_MIN_HEIGHT_M`` above the table top (or, on a flatter view, the upper
        half of its heights): where a person would point. A mug's or bowl's inside floor, a few
        millimetres up, is the object's but looks like the table to a depth segmenter, so it is
        never the pixel. The reset frame's pixel is kept while the target is out of view."""
        import cv2

        mask = np.asarray(instance) == self.target.instance_id
        if mask.any():
            height = self._height_above_table(depth_m)
            high = mask & (height >= min(TARGET_PIXEL_MIN_HEIGHT_M, 0.5 * float(height[mask].max())))
            part = (high if high.any() else mask).astype(np.uint8)
            dist = cv2.distanceTransform(np.pad(part, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
            v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
            self._last_target_pixel = np.array([u, v], dtype=np.int64)
        elif not hasattr(self, "_last_target_pixel"):
            self._last_target_pixel = np.zeros(2, dtype=np.int64)
        return self._last_target_pixel.copy()

    def _height_above_table(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) world height above the table top of each pixel of a rendered depth (metres; 0
        where no depth)."""
        d = np.asarray(depth_m, dtype=np.float64)
        H, W = d.shape
        v, u = np.mgrid[0:H, 0:W]
        rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(d)], -1)
        z_world = (rays @ self._camera_pose[2, :3]) * d + self._camera_pose[2, 3]
        return np.where(d > 0, z_world - self._scene.support.top_z_m, 0.0)

    def _info(self, extra: dict) -> dict:
        info = {
            "target_id": int(self.target.instance_id),
            "target_category": self.target.shape.category,
            "objects": self.object_states(),
            "robot_base_position": self.robot_base_position.copy(),
            "execution": self.execution,
            "table_top_z_m": float(self._scene.support.top_z_m),
        }
        info.update(extra)
        return info

    # ---------------------------------------------------------------------------------------
    # Actions
    # ---------------------------------------------------------------------------------------

    def _check_action(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an array of {self.action_space.shape[0]} numbers, got "
                             f"{type(action).__name__} {str(action)[:60]!r}") from None
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        # float32 bounds: allow their rounding, nothing more
        lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
        bad = (a < lo - 1e-6) | (a > hi + 1e-6)
        if np.any(bad):
            idx = np.nonzero(bad)[0].tolist()
            raise ValueError(f"action outside the action space at index {idx}: {a[idx].tolist()} "
                             f"not within [{lo[idx].tolist()}, {hi[idx].tolist()}]")
        if self.control_mode == "grasp" and np.linalg.norm(a[3:7]) < 1e-3:
            raise ValueError(f"action quaternion {a[3:7].tolist()} has (near) zero norm")
        return a

    def _step_grasp(self, a: np.ndarray):
        self._attempts += 1
        out = self.executor.execute_grasp(a[:3], a[3:7] / np.linalg.norm(a[3:7]), float(a[7]), self._attempts)
        success = out["success"]
        # a failed attempt is followed by the next of max_attempts (an unreachable one too: the arm
        # did not move); the last one ends the episode: terminated when unreachable (as the
        # environment always did), else truncated; success and a blow-up terminate it
        last = self._attempts >= self.max_attempts
        terminated = bool(success or out["physics_error"] or (last and out["failure_reason"] == "unreachable"))
        truncated = bool(not terminated and last)
        if not terminated and not truncated:
            self.robot.reset()  # next attempt starts from home
        obs = self._observe() if not out["physics_error"] else self._safe_observation()
        return obs, float(success), terminated, truncated, self._info(out)

    def _safe_observation(self) -> dict:
        """Observation after a blow-up: the last rendered state can't be trusted, so zeros."""
        return {k: (np.zeros(s.shape, s.dtype) if isinstance(s, spaces.Box) else 0)
                for k, s in self.observation_space.spaces.items()} | {
            "K": self.K.copy(), "camera_pose": self._camera_pose.copy(),
            "target_id": int(self.target.instance_id), "target_class_id": int(self.target.class_id)}

    # ---- end-effector delta control -------------------------------------------------------------

    def _step_delta(self, a: np.ndarray):
        self._steps += 1
        pos, quat = self.robot.grasp_pose()
        target = np.clip(pos + self.ee_step_m * a[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        rot = Rotation.from_rotvec(self.ee_rot_step_rad * a[3:6]) * Rotation.from_quat(quat)
        res = self.executor.step_end_effector(target, rot.as_quat(), (a[6] + 1.0) / 2.0 * MAX_OPENING_M, 0.1)
        err = res["physics_error"]
        out = {"success": False, "failure_reason": None, "physics_error": err, "ik_error_m": res["ik_error_m"],
               "collision_with": res["collision_with"]}
        lift = res["lift_height_m"]
        if res["grasped"] and lift >= self.execution.success_height_m:
            self._held_s += 0.1
        else:
            self._held_s = 0.0
        self._max_lift = max(self._max_lift, lift)
        success = self._held_s >= self.execution.hold_time_s - 1e-9
        out.update(success=success, lift_height_m=lift, max_lift_height_m=self._max_lift, held_s=self._held_s,
                   finger_contacts=res["finger_contacts"])
        if err:
            out["failure_reason"] = "physics"
        terminated = bool(success or err)
        truncated = bool(not terminated and self._steps >= self.max_episode_steps)
        if not success and not err:
            # What the episode has failed by if it ends here: at its own step limit, or at the
            # limit of a wrapper (gymnasium.make's max_episode_steps is its TimeLimit's, not ours).
            out["failure_reason"] = "slipped" if self._max_lift > 0.01 else "missed"
        obs = self._observe() if not err else self._safe_observation()
        return obs, float(success), terminated, truncated, self._info(out)
