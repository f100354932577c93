"""CategoryGraspEnv: gymnasium API, determinism, grasp outcomes, camera/pose consistency."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import grasp_env
from grasp_env.env import WORKSPACE_HIGH, WORKSPACE_LOW, grasp_to_normalised, normalised_to_grasp
from grasp_env.policies import GroundTruthPolicy, SSPPosePolicy, perturb_pose
from grasp_env.robot import matrix_to_quat
from simdata.camera import backproject

SMALL = dict(image_width=160, image_height=120, shadows=False)
TOP_DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # grasp z (approach) = world -z


@pytest.fixture(scope="module")
def env():
    e = gym.make(grasp_env.ENV_ID, categories=("can",), render_mode="rgb_array", **SMALL)
    yield e
    e.close()


def _target(info):
    return next(o for o in info["objects"] if o["instance_id"] == info["target_id"])


@pytest.mark.parametrize("control_mode", ["grasp", "grasp_normalised"])
def test_env_checker_passes_without_warnings(control_mode):
    e = gym.make(grasp_env.ENV_ID, categories=("can",), control_mode=control_mode, image_width=64, image_height=48)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(e.unwrapped, skip_render_check=True)
        for key, space in e.observation_space.spaces.items():
            if isinstance(space, gym.spaces.Box):
                assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high)), key
    finally:
        e.close()


def test_normalised_actions_map_onto_the_workspace_and_back():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pos = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        grasp = np.concatenate([pos, q, [rng.uniform(0, 0.08)]])
        a = grasp_to_normalised(grasp)
        assert a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        back = normalised_to_grasp(a)
        assert np.allclose(back[:3], pos, atol=1e-6) and abs(back[7] - grasp[7]) < 1e-6
        assert abs(abs(np.dot(back[3:7], q)) - 1) < 1e-6  # the same rotation (q or -q)
    corners = normalised_to_grasp(np.array([-1, -1, -1, 0, 0, 0, -1.0])), normalised_to_grasp(np.ones(7))
    assert np.allclose(corners[0][:3], WORKSPACE_LOW) and np.allclose(corners[1][:3], WORKSPACE_HIGH)
    assert corners[0][7] == 0 and abs(corners[1][7] - 0.08) < 1e-12


def test_a_normalised_grasp_runs_as_the_raw_one():
    outcomes = []
    for mode in ("grasp", "grasp_normalised"):
        e = gym.make(grasp_env.ENV_ID, categories=("can",), control_mode=mode, **SMALL)
        obs, info = e.reset(seed=2)
        action, _ = GroundTruthPolicy().act(obs, info)
        if mode == "grasp_normalised":
            assert e.action_space.shape == (7,) and e.action_space.low.min() == -1
            action = grasp_to_normalised(action)
        _, reward, _, _, info = e.step(action)
        outcomes.append((reward, info["failure_reason"], round(info["lift_height_m"], 2)))
        e.close()
    assert outcomes[0] == outcomes[1] and outcomes[0][0] == 1.0


def test_render_list_holds_the_motion_of_a_grasp_from_a_view_showing_the_robot():
    e = gym.make(grasp_env.ENV_ID, categories=("can",), render_mode="rgb_array_list", render_width=96,
                 render_height=72, **SMALL)
    try:
        obs, info = e.reset(seed=1)
        still = e.render()
        assert len(still) == 1 and still[0].shape == (72, 96, 3) and e.render() == []
        action, _ = GroundTruthPolicy().act(obs, info)
        e.step(action)
        frames = e.render()
        # one frame every 1 / render_fps s of the motion: the approach, close, lift and hold take > 3 s
        assert len(frames) >= 3 * e.metadata["render_fps"]
        # the robot is in view and moves (the hold at the end stands still)
        diffs = [np.abs(frames[k].astype(int) - frames[k + 1].astype(int)).sum() for k in range(len(frames) - 1)]
        assert sum(d > 0 for d in diffs) >= len(diffs) // 2
        assert np.abs(still[0].astype(int) - frames[len(frames) // 2].astype(int)).sum() > 0
    finally:
        e.close()


def test_a_video_of_a_grasp(tmp_path):
    pytest.importorskip("moviepy")  # gymnasium's video writer (gymnasium[other])
    from gymnasium.utils.save_video import save_video

    e = gym.make(grasp_env.ENV_ID, categories=("can",), render_mode="rgb_array_list", render_width=64,
                 render_height=48, **SMALL)
    try:
        obs, info = e.reset(seed=1)
        e.step(GroundTruthPolicy().act(obs, info)[0])
        frames = e.render()
        save_video(frames, str(tmp_path), fps=e.metadata["render_fps"], name_prefix="grasp")
    finally:
        e.close()
    import imageio.v3 as iio

    video = next(tmp_path.glob("grasp*.mp4"))
    assert len(list(iio.imiter(video))) >= len(frames) - 1  # moviepy may drop the last frame


def test_async_vector_env_of_two():
    # spawned workers: a fork of a process that already holds an OpenGL (OSMesa) context can hang
    envs = gym.make_vec(grasp_env.ENV_ID, num_envs=2, vectorization_mode="async", categories=("can",),
                        image_width=64, image_height=48, vector_kwargs={"context": "spawn"})
    try:
        obs, infos = envs.reset(seed=[3, 4])
        assert obs["rgb"].shape == (2, 48, 64, 3) and obs["target_class_id"].tolist() == [4, 4]
        assert not np.array_equal(obs["rgb"][0], obs["rgb"][1])
        actions = np.stack([envs.single_action_space.sample() for _ in range(2)])
        actions[:, 3:7] = [0.0, 1.0, 0.0, 0.0]  # a valid quaternion (down-pointing grasps)
        obs, reward, terminated, truncated, infos = envs.step(actions)
        assert reward.shape == (2,) and terminated.shape == (2,)
        assert "failure_reason" in infos and len(infos["failure_reason"]) == 2
    finally:
        envs.close()


def test_render_and_spaces(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    img = env.render()
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8 and img.std() > 0  # render_width x render_height


def test_camera_sees_the_target_where_its_pose_says():
    e = gym.make(grasp_env.ENV_ID, categories=("can",), depth_noise=False, **SMALL)
    obs, info = e.reset(seed=2)
    e.close()
    tgt = _target(info)
    mask = obs["mask"] == obs["target_id"]
    assert mask.sum() > 20
    pts = backproject(obs["depth_mm"] / 1000.0, obs["K"], mask=mask)
    T = obs["camera_pose"] @ np.eye(4)
    world = pts @ T[:3, :3].T + T[:3, 3]
    P = tgt["pose_world"]
    local = (world - P[:3, 3]) @ P[:3, :3]  # object box frame
    # every target pixel lies inside its (metric) box, to the depth quantisation (1 mm)
    assert np.all(np.abs(local) <= tgt["size_m"] / 2 + 0.003)


def test_sensor_depth_is_the_exact_depth_with_sensor_noise():
    """The default depth is the rendered depth as a sensor reads it (simdata.noise): the same
    scene, camera and target as with exact depth, the depth within a few cm where both have
    one, some pixels lost (grazing angles, holes); its repeatability is test_same_seed_same_episode's."""
    obs = {}
    for noise in (True, False):
        e = gym.make(grasp_env.ENV_ID, categories=("can",), depth_noise=noise, **SMALL)
        obs[noise], _ = e.reset(seed=3)
        e.close()
    for k in ("rgb", "mask", "camera_pose", "target_id"):
        assert np.array_equal(obs[True][k], obs[False][k]), k
    noisy, exact = obs[True]["depth_mm"].astype(float), obs[False]["depth_mm"].astype(float)
    both = (noisy > 0) & (exact > 0)
    assert not np.array_equal(noisy, exact)
    assert both.sum() > 0.8 * (exact > 0).sum() and ((exact > 0) & (noisy == 0)).any()
    assert np.median(np.abs(noisy - exact)[both]) < 10.0  # mm
    with pytest.raises(ValueError, match="depth_noise"):
        gym.make(grasp_env.ENV_ID, categories=("can",), depth_noise="yes", **SMALL)


def test_same_seed_same_episode():
    outs = []
    for _ in range(2):
        e = gym.make(grasp_env.ENV_ID, categories=("can",), **SMALL)
        obs, info = e.reset(seed=5)
        action, _ = GroundTruthPolicy().act(obs, info)
        _, reward, term, trunc, info2 = e.step(action)
        outs.append((obs, reward, info2))
        e.close()
    (o1, r1, i1), (o2, r2, i2) = outs
    for k in ("rgb", "depth_mm", "mask", "camera_pose"):
        assert np.array_equal(o1[k], o2[k]), k
    assert r1 == r2 and i1["failure_reason"] == i2["failure_reason"]
    assert i1["lift_height_m"] == i2["lift_height_m"]
    assert np.array_equal(_target(i1)["pose_world"], _target(i2)["pose_world"])


def test_gt_policy_lifts_a_can(env):
    obs, info = env.reset(seed=1)
    before = _target(info)["pose_world"][:3, 3].copy()
    policy = GroundTruthPolicy()
    action, meta = policy.act(obs, info)
    assert meta["planner"] == "ok"
    obs, reward, terminated, truncated, info = env.step(action)
    assert info["success"] and reward == 1.0 and info["failure_reason"] is None
    assert terminated
    # independent of the env's own bookkeeping: the can's box centre went up >= 10 cm
    after = _target(info)["pose_world"][:3, 3]
    assert after[2] - before[2] >= 0.10
    assert min(info["finger_contacts"]) > 0
    policy.close()


def test_grasp_beside_the_object_misses(env):
    obs, info = env.reset(seed=1)
    t = _target(info)["pose_world"][:3, 3]
    away = np.array([t[0], t[1] + 0.2 * (1 if t[1] < 0 else -1), 0.05])
    action = np.concatenate([away, matrix_to_quat(TOP_DOWN), [0.08]]).astype(np.float32)
    _, reward, terminated, truncated, info = env.step(action)
    assert reward == 0.0 and info["failure_reason"] == "missed" and not info["success"]
    assert terminated or truncated


def test_unreachable_grasp_is_a_failed_attempt(env):
    env.reset(seed=1)
    # approach from below the table, at the far corner of the workspace
    R = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    action = np.concatenate([[0.45, 0.45, 0.0], matrix_to_quat(R), [0.08]]).astype(np.float32)
    _, reward, terminated, truncated, info = env.step(action)
    # the last attempt (max_attempts 1) ends the episode
    assert terminated and not truncated and info["failure_reason"] == "unreachable" and reward == 0.0
    two = gym.make(grasp_env.ENV_ID, categories=("can",), max_attempts=2, **SMALL)
    try:
        two.reset(seed=1)
        _, _, terminated, truncated, info = two.step(action)
        assert info["failure_reason"] == "unreachable" and not terminated and not truncated  # one more try
        _, _, terminated, truncated, info = two.step(action)
        assert terminated and not truncated
    finally:
        two.close()


def test_physics_blow_up_ends_the_episode_with_a_flag(env):
    import pybullet as p

    obs, info = env.reset(seed=1)
    u = env.unwrapped
    # a solver explosion, as a NaN-free stand-in: the target flies off at 50 m/s
    p.resetBaseVelocity(u.body_of(info["target_id"]), [0, 0, 50.0], [0, 0, 0], physicsClientId=u.physics_client)
    action, _ = GroundTruthPolicy().act(obs, info)
    obs, reward, terminated, truncated, info = env.step(action)
    assert terminated and info["physics_error"] and info["failure_reason"] == "physics" and reward == 0.0
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("bad", [
    np.zeros(7, np.float32),  # wrong shape
    np.array([0, 0, 0.1, 0, 0, 0, 1, 0.09], np.float32),  # opening beyond 8 cm
    np.array([0, 0, 0.1, 0, 0, 0, 0, 0.05], np.float32),  # zero quaternion
    np.array([np.nan, 0, 0.1, 0, 0, 0, 1, 0.05], np.float32),
    np.array([2.0, 0, 0.1, 0, 0, 0, 1, 0.05], np.float32),  # outside the workspace
    np.array([0, 0, 0.1, 0, 0, 0, np.inf, 0.05]),  # inf
    ["a"] * 8,  # not numbers
    None,
    [[0, 0, 0.1, 0], [0, 0, 1, 0.05]],  # wrong shape (2, 4)
])
def test_bad_actions_are_rejected(env, bad):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_ee_delta_moves_the_hand():
    e = gym.make(grasp_env.ENV_ID, categories=("can",), control_mode="ee_delta", **SMALL)
    try:
        obs, _ = e.reset(seed=0)
        z0 = obs["gripper_pose"][2]
        for _ in range(5):
            obs, reward, term, trunc, info = e.step(np.array([0, 0, -1, 0, 0, 0, 1], np.float32))
        # 5 steps of -2 cm each (position control lags a little)
        assert -0.11 < obs["gripper_pose"][2] - z0 < -0.07
        assert reward == 0.0 and not term
        with pytest.raises(ValueError, match="action"):
            e.step(np.array([0, 0, -2, 0, 0, 0, 1], np.float32))
    finally:
        e.close()


def test_perturb_pose_has_exact_errors():
    rng = np.random.default_rng(0)
    R, t, s = np.eye(3), np.zeros(3), np.ones(3)
    R2, t2, s2 = perturb_pose(R, t, s, 10.0, 0.02, 0.1, rng)
    angle = np.degrees(np.arccos(np.clip((np.trace(R2 @ R.T) - 1) / 2, -1, 1)))
    assert abs(angle - 10.0) < 1e-6 and abs(np.linalg.norm(t2 - t) - 0.02) < 1e-12
    assert np.allclose(s2, 1.1) or np.allclose(s2, 0.9)
    with pytest.raises(ValueError, match="rot_deg"):
        perturb_pose(R, t, s, -1.0, 0.0, 0.0, rng)


def test_constructor_validates():
    with pytest.raises(ValueError, match="control_mode"):
        grasp_env.env.CategoryGraspEnv(control_mode="torque")
    with pytest.raises(ValueError, match="categor"):
        grasp_env.env.CategoryGraspEnv(categories=("teapot",))
    with pytest.raises(ValueError, match="render_mode"):
        grasp_env.env.CategoryGraspEnv(render_mode="human")


@pytest.mark.parametrize("kwargs, needle", [
    ({"image_width": 0}, "image_width"),
    ({"image_height": "120"}, "image_height"),
    ({"camera_distance_m": (-1.0, -0.5)}, "camera_distance_m"),
    ({"camera_distance_m": (0.9, 0.6)}, "camera_distance_m"),
    ({"camera_elevation_deg": (40.0, 120.0)}, "camera_elevation_deg"),
    ({"camera_azimuth_deg": (float("nan"), 0.0)}, "camera_azimuth_deg"),
    ({"time_step_s": 0.0}, "time_step_s"),
    ({"time_step_s": float("nan")}, "time_step_s"),
    ({"graspable_targets": "no"}, "graspable_targets"),
    ({"shadows": "no"}, "shadows"),
])
def test_constructor_names_the_bad_argument(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        grasp_env.env.CategoryGraspEnv(**{**SMALL, **kwargs})


def test_ee_delta_truncation_by_gymnasiums_time_limit_reads_a_failure_reason():
    # gymnasium.make takes max_episode_steps for its own TimeLimit wrapper: the env must still say why
    e = gym.make(grasp_env.ENV_ID, categories=("can",), control_mode="ee_delta", max_episode_steps=2, **SMALL)
    try:
        e.reset(seed=0)
        _, _, term, trunc, info = e.step(np.zeros(7, np.float32))
        assert not term and not trunc and info["failure_reason"] == "missed"
        _, _, term, trunc, info = e.step(np.zeros(7, np.float32))
        assert trunc and not term and info["failure_reason"] == "missed"
    finally:
        e.close()


class _OraclePredictor:
    """ssp_pose.Predictor's interface answering with the true camera-frame pose, mugs in SPD's
    body-centred convention, as the real estimator does."""

    def __init__(self, info, obs):
        self.info, self.obs = info, obs

    def predict(self, rgb, depth_mm, masks, class_ids, K):
        assert masks.shape == (1,) + depth_mm.shape and masks.dtype == bool
        tgt = _target(self.info)
        T = np.linalg.inv(self.obs["camera_pose"]) @ tgt["pose_world"]
        R, t, size = T[:3, :3], T[:3, 3], tgt["size_m"].copy()
        if tgt["category"] == "mug":  # box-centred -> body-centred (inverse of mug_body_to_box)
            r = size[2] / 2
            half = size[0] - r
            t = t - R[:, 0] * (half - r) / 2
            size[0] = 2 * half
        return [{"R": R, "t": t, "size": size, "score": 1.0, "valid": True}]


@pytest.mark.parametrize("category", ["can", "mug"])
def test_ssp_policy_maps_camera_estimates_to_the_world(category):
    e = gym.make(grasp_env.ENV_ID, categories=(category,), **SMALL)
    try:
        obs, info = e.reset(seed=0)
        policy = SSPPosePolicy(predictor=_OraclePredictor(info, obs), refine="none")  # the mapping alone
        action, meta = policy.act(obs, info)
        tgt = _target(info)
        assert np.allclose(meta["pose_R"], tgt["pose_world"][:3, :3], atol=1e-9)
        assert np.allclose(meta["pose_t"], tgt["pose_world"][:3, 3], atol=1e-9)
        assert np.allclose(meta["pose_size"], tgt["size_m"], atol=1e-9)
        assert e.action_space.contains(action)
        policy.close()
    finally:
        e.close()


@pytest.mark.parametrize("category", ["can", "mug"])
def test_ssp_policy_icp_refinement_keeps_a_true_estimate_and_fixes_an_offset(category):
    """With --refine icp a true estimate stays within a centimetre, and an estimate 1 cm off and
    10 % too wide comes back nearer the truth (the prior fitted to the target's depth points; exact
    depth, so that the bounds test the fit, not the sensor model)."""
    e = gym.make(grasp_env.ENV_ID, categories=(category,), depth_noise=False, **SMALL)
    try:
        obs, info = e.reset(seed=0)
        tgt = _target(info)
        oracle = _OraclePredictor(info, obs)
        policy = SSPPosePolicy(predictor=oracle, refine="icp")
        _, meta = policy.act(obs, info)
        assert meta["refine"]["cost"] <= meta["refine"]["cost_initial"]
        assert np.allclose(meta["estimate_t"], tgt["pose_world"][:3, 3], atol=1e-9)
        assert np.linalg.norm(meta["pose_t"] - tgt["pose_world"][:3, 3]) < 0.01

        class Offset(_OraclePredictor):
            def predict(self, *a):
                out = super().predict(*a)
                cam = self.obs["camera_pose"][:3, :3]
                out[0]["t"] = out[0]["t"] + cam.T @ np.array([0.008, 0.0, 0.006])  # world offset
                out[0]["size"] = out[0]["size"] * 1.1
                return out

        _, meta = SSPPosePolicy(predictor=Offset(info, obs), refine="icp").act(obs, info)
        t_gt = tgt["pose_world"][:3, 3]
        before = np.linalg.norm(meta["estimate_t"] - t_gt)
        after = np.linalg.norm(meta["pose_t"] - t_gt)
        assert after < 0.6 * before, (before, after)
        assert np.abs(meta["pose_size"] / tgt["size_m"] - 1).mean() < 0.15
        with pytest.raises(ValueError, match="refine"):
            SSPPosePolicy(predictor=oracle, refine="magic")
        with pytest.raises(ValueError, match="mug_frame='body'"):
            SSPPosePolicy(predictor=oracle, refine="icp", mug_frame="box")
        with pytest.raises(ValueError, match="rotation_search"):  # it would be silently ignored
            SSPPosePolicy(predictor=oracle, rotation_search=True)
        with pytest.raises(ValueError, match="resamples"):
            SSPPosePolicy(predictor=oracle, resamples=4)
        policy.close()
    finally:
        e.close()


def test_the_target_is_always_visible():
    """The camera is resampled (and the target drawn among what it sees) until the target covers
    min_target_fraction of the image: a vision policy always has something to look at."""
    e = gym.make(grasp_env.ENV_ID, categories=("bowl", "mug"), **{**SMALL, "num_objects": (3, 3)})
    try:
        need = e.unwrapped.min_target_pixels
        assert need == int(np.ceil(0.002 * SMALL["image_width"] * SMALL["image_height"]))
        for seed in range(4):
            obs, info = e.reset(seed=seed)
            assert (obs["mask"] == obs["target_id"]).sum() >= need, seed
    finally:
        e.close()
    with pytest.raises(ValueError, match="min_target_fraction"):
        grasp_env.env.CategoryGraspEnv(min_target_fraction=1.5)


def test_target_in_view_keeps_the_target_inside_the_image():
    """Laptops framed with the other objects are often cut off by the image border; with
    target_in_view the camera is resampled (then aimed at the candidates) until the target is
    whole, and an episode whose first camera already saw it whole is the default's own."""
    from grasp_env.env import _touches_border

    kw = dict(categories=("laptop",), num_objects=(1, 3), **SMALL)
    runs = {}
    for tv in (False, True):
        e = gym.make(grasp_env.ENV_ID, target_in_view=tv, **kw)
        try:
            runs[tv] = [e.reset(seed=s)[0] for s in range(6)]
        finally:
            e.close()
    cut = [_touches_border(o["mask"], o["target_id"]) for o in runs[False]]
    assert sum(cut) >= 2, cut  # the default cuts laptops off (4 of these 6 seeds)
    for s, (a, b) in enumerate(zip(runs[False], runs[True])):
        assert not _touches_border(b["mask"], b["target_id"]), s
        if not cut[s]:
            assert np.array_equal(a["camera_pose"], b["camera_pose"]) and np.array_equal(a["depth_mm"], b["depth_mm"]), s
    assert _touches_border(np.pad(np.ones((2, 2), np.uint8), ((0, 3), (4, 0))), 1)
    assert not _touches_border(np.pad(np.ones((2, 2), np.uint8), 1), 1)
    with pytest.raises(ValueError, match="target_in_view"):
        gym.make(grasp_env.ENV_ID, target_in_view="yes", **SMALL)


def test_env_draws_objects_from_a_mesh_folder(tmp_path):
    """gymnasium.make(..., meshes=DIR): the objects are the folder's meshes (trimesh primitives
    here), placed, seen and grasped like procedural ones."""
    import trimesh

    (tmp_path / "can").mkdir()
    trimesh.creation.cylinder(radius=0.03, height=0.12, sections=32).export(tmp_path / "can" / "tin.obj")
    (tmp_path / "can" / "tin.json").write_text('{"up": "+z"}')
    (tmp_path / "bowl").mkdir()
    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(tmp_path / "bowl" / "cube.obj")
    e = gym.make(grasp_env.ENV_ID, categories=("can",), meshes=str(tmp_path), **SMALL)
    try:
        obs, info = e.reset(seed=0)
        target = next(o for o in e.unwrapped.scene.objects if o.instance_id == info["target_id"])
        assert target.shape.instance_id.startswith("can-mesh-tin-")
        assert np.allclose(target.shape.size_m, [0.06, 0.12, 0.06], atol=2e-3)  # z-up file -> NOCS y up
        assert (obs["mask"] == obs["target_id"]).sum() > 20
        action, meta = GroundTruthPolicy().act(obs, info)
        _, reward, _, _, info = e.step(action)
        assert reward == 1.0 and info["success"], info["failure_reason"]
    finally:
        e.close()
    with pytest.raises(ValueError, match="meshes"):
        grasp_env.env.CategoryGraspEnv(meshes=str(tmp_path / "missing"))


def test_vision_policies_with_segment_masks_use_no_simulator_mask():
    """masks="segment": the mask handed to the estimator comes from the depth image and the target
    pixel (the simulator's mask is blanked out), and it covers the target (exact depth: at this
    tiny image size the sensor's dropouts cost the segment IoU, see test_segment)."""
    from grasp_env.policies import HeuristicPolicy

    e = gym.make(grasp_env.ENV_ID, categories=("can", "bowl"), num_objects=(2, 2), depth_noise=False, **SMALL)
    try:
        obs, info = e.reset(seed=4)
        truth = obs["mask"] == obs["target_id"]
        seen = {}

        class Spy(_OraclePredictor):
            def predict(self, rgb, depth_mm, masks, class_ids, K):
                seen["mask"] = masks[0]
                return super().predict(rgb, depth_mm, masks, class_ids, K)

        blind = dict(obs, mask=np.zeros_like(obs["mask"]), target_id=0)
        action, meta = SSPPosePolicy(predictor=Spy(info, obs), masks="segment").act(blind, info)
        iou = (seen["mask"] & truth).sum() / (seen["mask"] | truth).sum()
        assert iou > 0.7 and e.action_space.contains(action)
        action, meta = HeuristicPolicy(masks="segment").act(blind, info)
        assert meta["num_points"] > 20 and e.action_space.contains(action)
        with pytest.raises(ValueError, match="masks"):
            HeuristicPolicy(masks="oracle")
    finally:
        e.close()


@pytest.mark.parametrize("category", ["mug", "bowl"])
def test_target_pixel_is_never_a_cavity_floor(category):
    """Seed 7000 looks into the cavity: the pixel farthest from the mask's border lies on the
    inside floor, about 1 cm up, which the depth segmenter takes for the table; the target pixel
    stands at least 2 cm above the table, and the segment under it is the target."""
    import cv2

    from ssp_pose.detect import mask_at_pixel, segment_tabletop

    e = gym.make(grasp_env.ENV_ID, categories=(category,), depth_noise=False)
    try:
        obs, info = e.reset(seed=7000)
        truth = obs["mask"] == obs["target_id"]
        pts = backproject(obs["depth_mm"] / 1000.0, obs["K"])  # (H*W, 3) camera frame
        T = obs["camera_pose"]
        height = (pts @ T[:3, :3].T + T[:3, 3])[:, 2].reshape(truth.shape) - info["table_top_z_m"]
        dist = cv2.distanceTransform(np.pad(truth.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
        assert height[v, u] < 0.015  # the trap is in this view
        tu, tv = obs["target_pixel"]
        assert truth[tv, tu] and height[tv, tu] >= 0.02 - 1e-3
        seg = mask_at_pixel(segment_tabletop(obs["depth_mm"] / 1000.0, obs["K"]), (tu, tv))
        assert (seg & truth).sum() / (seg | truth).sum() > 0.8
    finally:
        e.close()


def test_detect_masks_policy_takes_the_categorys_best_detection():
    """masks="detect": the policy gets no pixel and no simulator mask, only the category; it takes
    the highest-scoring detection of that category, and reports how it relates to the target."""
    from grasp_env.policies import DETECTION_OUTCOMES

    e = gym.make(grasp_env.ENV_ID, categories=("can",), num_objects=(2, 2), depth_noise=False, **SMALL)
    try:
        obs, info = e.reset(seed=4)
        truth = obs["mask"] == obs["target_id"]
        other = (obs["mask"] != obs["target_id"]) & (obs["mask"] > 0)
        seen = {}

        class Detections:
            def __init__(self, masks, classes, scores):
                self.out = {"masks": np.stack(masks) if masks else np.zeros((0,) + truth.shape, bool),
                            "class_ids": np.array(classes, np.int64), "scores": np.array(scores)}

            def detect(self, rgb, depth_mm, K, return_labels=False):
                labels = np.zeros(truth.shape, np.int32)
                for k, m in enumerate(self.out["masks"]):
                    labels[m] = k + 1
                return (self.out, labels) if return_labels else self.out

        class Spy(_OraclePredictor):
            def predict(self, rgb, depth_mm, masks, class_ids, K):
                seen["mask"] = masks[0]
                return super().predict(rgb, depth_mm, masks, class_ids, K)

        can = obs["target_class_id"]
        policy = SSPPosePolicy(predictor=Spy(info, obs), masks="detect",
                               detector=Detections([truth, other], [can, can], [0.9, 0.4]))
        action, meta = policy.act(obs, info)
        assert np.array_equal(seen["mask"], truth) and e.action_space.contains(action)
        assert meta["detection"]["outcome"] == "ok" and meta["detection"]["n_of_class"] == 2
        policy.detector = Detections([truth, other], [can, can], [0.3, 0.8])
        _, meta = policy.act(obs, info)
        assert meta["detection"]["outcome"] == "other_instance"
        policy.detector = Detections([truth], [1 if can != 1 else 2], [0.9])  # another category only
        action, meta = policy.act(obs, info)
        assert meta["planner"] == "no_detection" and meta["detection"]["outcome"] == "none_detected"
        assert e.action_space.contains(action) and set(DETECTION_OUTCOMES) >= {"ok", "none_detected"}
    finally:
        e.close()


def test_category_task_accepts_any_object_of_the_category():
    """task="category": a grasp of another can than the target lifts a can, which succeeds; the
    same grasp in the instance task touches a non-target object and fails."""
    results = {}
    for task in ("instance", "category"):
        e = gym.make(grasp_env.ENV_ID, categories=("can",), num_objects=(2, 2), task=task, **SMALL)
        try:
            obs, info = e.reset(seed=3)
            other = next(o["instance_id"] for o in info["objects"] if o["instance_id"] != info["target_id"])
            action, _ = GroundTruthPolicy().act(obs, dict(info, target_id=other))  # plan on the other can
            _, _, _, _, out = e.step(action)
            results[task] = (out["success"], out.get("grasped_id"))
        finally:
            e.close()
    assert results["category"] == (True, other)
    assert results["instance"][0] is False
    with pytest.raises(ValueError, match="task"):
        gym.make(grasp_env.ENV_ID, task="any")
