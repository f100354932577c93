"""Any pose estimator in the grasp benchmark: live (--policy estimator), offline (--export, then
--policy replay), and the errors of the pose each episode planned on."""
import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest

from _scripts import load_script
from grasp_env import benchmark
from grasp_env.exchange import episode_name, read_episode_pose
from grasp_env.policies import EstimatorPolicy, GroundTruthPolicy, SSPPosePolicy
from grasp_env.planner import mug_body_to_box
from simdata import nocs_io

ROOT = Path(__file__).resolve().parents[1]
SIZE = ["--image-size", "160x120", "--num-objects", "1,2", "--failure-images", "0"]


def _docs_estimator_module(tmp_path):
    """The python block of docs/grasp_env.md, as a user would save it."""
    text = (ROOT / "docs" / "grasp_env.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "def ssp_estimator" in b)
    assert len(code.strip().splitlines()) <= 12
    path = tmp_path / "docs_estimators.py"
    path.write_text(code)
    spec = importlib.util.spec_from_file_location("docs_estimators", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, path


def _env(category):
    cfg = benchmark.RolloutConfig("gt", 1, 0, "unused", (category,), num_objects=(1, 2), image_width=160,
                                  image_height=120, failure_images=0)
    return benchmark.make_env(cfg, category)


def test_the_documented_ssp_estimator_grasps_as_the_ssp_policy(tmp_path):
    module, _ = _docs_estimator_module(tmp_path)
    from ssp_pose.infer import SHIPPED_CHECKPOINT

    env = _env("mug")
    ssp, mine = SSPPosePolicy(str(SHIPPED_CHECKPOINT)), EstimatorPolicy(module.ssp_estimator)
    try:
        for seed in (3, 4):
            a = benchmark.run_episode(env, ssp, "mug", seed)
            b = benchmark.run_episode(env, mine, "mug", seed)
            assert "estimator_error" not in b
            for key in ("success", "failure_reason", "planner", "template", "lift_height_m"):
                assert a[key] == b[key], (seed, key, a[key], b[key])
            for key in ("rot_err_deg", "trans_err_cm", "size_err"):
                assert abs(a[key] - b[key]) < 1e-9, (seed, key)
    finally:
        ssp.close()
        mine.close()
        env.close()


def _raising(rgb, depth_m, K, mask, category):
    assert rgb.dtype == np.uint8 and rgb.shape == mask.shape + (3,) and mask.dtype == bool
    assert depth_m.dtype == np.float32 and K.shape == (3, 3) and category == "can"
    raise RuntimeError("my network is down")


def _answers_garbage(rgb, depth_m, K, mask, category):
    return {"R": np.ones((3, 3)), "t_m": [0, 0, 1], "size_m": [0.1, 0.1, 0.1]}


def test_estimator_errors_are_recorded_not_raised():
    env = _env("can")
    try:
        for fn, needle in ((_raising, "RuntimeError: my network is down"), (_answers_garbage, "not a rotation")):
            policy = EstimatorPolicy(fn)
            rec = benchmark.run_episode(env, policy, "can", 0)
            policy.close()
            assert needle in rec["estimator_error"] and rec["planner"] == "estimator_error"
            assert isinstance(rec["success"], bool)
    finally:
        env.close()
    assert benchmark.summarise([rec, {**rec, "estimator_error": None}])["estimator_errors"] == 2


def _box_to_mug_body(R, t, size):
    """SPD's body-centred mug pose from the box-centred one (the inverse of mug_body_to_box)."""
    r = size[2] / 2
    size_body = np.array(size, dtype=np.float64)
    size_body[0] = 2 * (size[0] - r)
    shift = (size_body[0] / 2 - r) / 2
    return R, t - shift * R[:, 0], size_body


def test_export_then_replay_of_ground_truth_grasps_as_ground_truth(tmp_path):
    rollout = load_script("rollout", "rollout")
    frames, poses = tmp_path / "frames", tmp_path / "poses"
    gt = rollout.main(["--policy", "gt", "--episodes", "1", "--seed", "5", "--categories", "can,mug",
                       "--export", str(frames), "--out", str(tmp_path / "gt"), *SIZE])
    gt_recs = [json.loads(l) for l in (tmp_path / "gt" / "episodes.jsonl").read_text().splitlines()]
    env = {c: _env(c) for c in ("can", "mug")}
    for rec in gt_recs:
        cat, seed = rec["category"], rec["seed"]
        d = frames / episode_name(cat, seed)
        episode = json.loads((d / "episode.json").read_text())
        mask = nocs_io.read_mask(d / "0000_mask.png")
        assert episode["target_instance_id"] in np.unique(mask)
        assert nocs_io.read_depth(d / "0000_depth.png").shape == (120, 160)
        meta_ids = {m.instance_id for m in nocs_io.read_meta(d / "0000_meta.txt")}
        assert set(np.unique(mask).tolist()) - {255} <= meta_ids
        # the ground truth of the exported frame, in the camera frame, as an estimator answers
        _, info = env[cat].reset(seed=seed)
        target = next(o for o in info["objects"] if o["instance_id"] == episode["target_instance_id"])
        T = np.linalg.inv(np.asarray(episode["camera_pose"])) @ np.asarray(target["pose_world"])
        R, t, size = T[:3, :3], T[:3, 3], np.asarray(target["size_m"])
        if cat == "mug":
            R, t, size = _box_to_mug_body(R, t, size)
            assert np.allclose(mug_body_to_box(R, t, size)[1], T[:3, 3])
            # a results pickle, as scripts/predict.py and SPD write them
            s = float(np.linalg.norm(size))
            RT = np.eye(4)
            RT[:3, :3], RT[:3, 3] = s * R, t
            box = nocs_io.mask_bbox(mask, episode["target_instance_id"])
            res = {"pred_class_ids": np.array([episode["target_class_id"]]), "pred_bboxes": box[None],
                   "pred_RTs": RT[None], "pred_scales": (size / s)[None], "pred_scores": np.ones(1)}
            (poses / d.name).mkdir(parents=True)
            nocs_io.write_pickle(poses / d.name / "results_0000.pkl", res)
        else:
            (poses / d.name).mkdir(parents=True)
            (poses / d.name / "poses.json").write_text(json.dumps({"instances": [
                {"instance_id": episode["target_instance_id"], "valid": True, "R": R.tolist(), "t_m": t.tolist(),
                 "size_m": size.tolist()}]}))
        back = read_episode_pose(poses, cat, seed, episode["target_instance_id"], episode["target_class_id"],
                                 mask == episode["target_instance_id"])
        assert np.allclose(back["R"], R) and np.allclose(back["t_m"], t) and np.allclose(back["size_m"], size)
    for e in env.values():
        e.close()
    rollout.main(["--policy", "replay", "--poses", str(poses), "--episodes", "1", "--seed", "5",
                  "--categories", "can,mug", "--out", str(tmp_path / "replay"), *SIZE])
    replay = [json.loads(l) for l in (tmp_path / "replay" / "episodes.jsonl").read_text().splitlines()]
    for a, b in zip(gt_recs, replay):
        # the same pose; the obstacles are those the camera sees (gt plans on the true boxes)
        assert (a["success"], a["failure_reason"]) == (b["success"], b["failure_reason"])
        assert b["rot_err_deg"] < 1e-3 and b["trans_err_cm"] < 1e-4 and b["size_err"] < 1e-6
    # an episode without a pose on file is an estimator error of that episode
    rollout.main(["--policy", "replay", "--poses", str(poses), "--episodes", "1", "--seed", "6",
                  "--categories", "can", "--out", str(tmp_path / "missing"), *SIZE])
    rec = json.loads((tmp_path / "missing" / "episodes.jsonl").read_text())
    assert "no poses.json or results pickle" in rec["estimator_error"]


@pytest.mark.parametrize("args,needle", [
    (["--policy", "estimator"], "--estimator"),
    (["--policy", "gt", "--estimator", "math:sqrt"], "--estimator"),
    (["--policy", "estimator", "--estimator", "no_such_module_xyz:f"], "cannot import"),
    (["--policy", "estimator", "--estimator", "math:no_such_function"], "no callable"),
    (["--policy", "estimator", "--estimator", "nocolon"], "MODULE:NAME"),
    (["--policy", "replay"], "--poses"),
    (["--policy", "replay", "--poses", "/nonexistent/poses"], "no such folder"),
])
def test_bad_estimator_arguments_one_line_exit_2(tmp_path, capsys, args, needle):
    rollout = load_script("rollout", "rollout")
    with pytest.raises(SystemExit) as e:
        rollout.main(args + ["--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
