"""The grasp benchmark (grasp_env.benchmark) and its command line (scripts/rollout.py): summaries,
failure tables, worker-count independence, and bad input answered with one line."""
import json

import numpy as np
import pytest

from _scripts import load_script
from grasp_env import benchmark


def _rollout_module():
    return load_script("rollout", "rollout")


def test_wilson_interval_solves_its_equation():
    z = 1.959963984540054
    for k, n in ((0, 10), (3, 10), (9, 10), (10, 10), (40, 57)):
        lo, hi = benchmark.wilson_interval(k, n)
        phat = k / n
        for bound in (lo, hi):  # (phat - p)^2 = z^2 p (1 - p) / n at both ends
            assert abs((phat - bound) ** 2 - z * z * bound * (1 - bound) / n) < 1e-12
        assert lo <= phat <= hi


def test_failure_table_counts_every_failure():
    recs = [{"category": "can", "success": False, "failure_reason": "missed", "template": "body_top", "planner": "ok"},
            {"category": "can", "success": False, "failure_reason": "missed", "template": "body_top", "planner": "ok"},
            {"category": "mug", "success": False, "failure_reason": "slipped", "template": "handle", "planner": "ok"},
            {"category": "mug", "success": True, "failure_reason": None, "template": "handle", "planner": "ok"}]
    rows = benchmark.failure_table(recs)
    assert rows[0] == {"category": "can", "reason": "missed", "template": "body_top", "planner": "ok", "count": 2}
    assert sum(r["count"] for r in rows) == 3
    assert benchmark.failure_table_markdown(rows).count("\n") == 2 + len(rows)


def test_rollout_writes_a_consistent_summary(tmp_path):
    rollout = _rollout_module()
    summary = rollout.main(["--policy", "gt", "--episodes", "2", "--categories", "can", "--num-objects", "1,1",
                            "--image-size", "160x120", "--out", str(tmp_path)])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 2 and on_disk["episodes"] == 2
    assert on_disk["success_rate"] == np.mean([r["success"] for r in records]) == summary["success_rate"]
    assert sum(on_disk["failure_reasons"].values()) == sum(not r["success"] for r in records)
    assert sum(r["count"] for r in on_disk["failure_table"]) == sum(not r["success"] for r in records)
    assert on_disk["median_episode_s"] == pytest.approx(np.median([r["wall_s"] for r in records]))
    # the planner's pose is the ground truth: zero pose errors, recorded per episode and as medians
    assert all(r["rot_err_deg"] < 1e-3 and r["trans_err_cm"] < 1e-6 and r["size_err"] < 1e-9 for r in records)
    assert on_disk["median_pose_errors"]["can"]["trans_err_cm"] < 1e-6
    assert (tmp_path / "success.png").stat().st_size > 0 and (tmp_path / "failures.md").exists()
    assert len(list((tmp_path / "failures").glob("*.png"))) == len(on_disk["failure_images"])


def test_results_do_not_depend_on_the_worker_count():
    """Noisy poses (random per episode) and several categories: one process and two give the
    same records, in the same order."""
    cfg = benchmark.RolloutConfig("noisy", 1, 40, "unused", ("can", "bowl"), num_objects=(1, 2), image_width=64,
                                  image_height=48, failure_images=0)
    kw = {"noise_rot_deg": 15.0, "noise_trans_cm": 1.5, "noise_size_frac": 0.0, "noise_axis": "random"}
    one = benchmark.run_episodes(cfg, kw, log=lambda *_: None)
    two = benchmark.run_episodes(__import__("dataclasses").replace(cfg, workers=2), kw, log=lambda *_: None)
    strip = [[{k: v for k, v in r.items() if k != "wall_s"} for r in recs] for recs in (one, two)]
    assert strip[0] == strip[1]
    assert [(r["category"], r["seed"]) for r in one] == [("can", 40), ("bowl", 40)]
    assert all(abs(r["trans_err_cm"] - 1.5) < 1e-9 for r in one)


def test_rotation_search_reaches_the_config(tmp_path):
    cfg = _rollout_module().parse_args(["--policy", "ssp", "--rotation-search", "--out", str(tmp_path / "o")])
    assert cfg.rotation_search is True and cfg.depth_noise is True and cfg.refine == "icp"
    assert _rollout_module().parse_args(["--policy", "gt", "--out", str(tmp_path / "p")]).rotation_search is None
    cfg = _rollout_module().parse_args(["--policy", "ssp", "--resamples", "4", "--out", str(tmp_path / "q")])
    assert cfg.resamples == 4 and cfg.rotation_search is None  # the Predictor's default
    policy = benchmark.build_policy(cfg, {})  # the shipped checkpoint's predictor gets the draws
    try:
        assert policy.predictor.resamples == 4 and policy.predictor.rotation_search is True
    finally:
        policy.close()
    cfg = _rollout_module().parse_args(["--policy", "ssp", "--no-rotation-search", "--out", str(tmp_path / "s")])
    policy = benchmark.build_policy(cfg, {})
    try:
        assert cfg.rotation_search is False and policy.predictor.rotation_search is False
    finally:
        policy.close()
    assert _rollout_module().parse_args(["--policy", "ssp", "--out", str(tmp_path / "r")]).resamples == 1


def test_target_in_view_reaches_the_environment(tmp_path):
    cfg = _rollout_module().parse_args(["--policy", "gt", "--target-in-view", "--out", str(tmp_path / "v")])
    assert cfg.target_in_view is True
    assert _rollout_module().parse_args(["--policy", "gt", "--out", str(tmp_path / "w")]).target_in_view is False
    env = benchmark.make_env(__import__("dataclasses").replace(cfg, image_width=64, image_height=48,
                                                               failure_images=0), "laptop")
    try:
        assert env.unwrapped.target_in_view is True
    finally:
        env.close()


@pytest.mark.parametrize("args, needle", [
    (["--policy", "teleport"], "--policy"),
    (["--policy", "gt", "--episodes", "0"], "--episodes"),
    (["--policy", "gt", "--episodes", "two"], "--episodes"),
    (["--policy", "gt", "--categories", "teapot"], "teapot"),
    (["--policy", "gt", "--workers", "-1"], "--workers"),
    (["--policy", "noisy", "--noise-rot", "nan"], "--noise-rot"),
    (["--policy", "gt", "--image-size", "big"], "--image-size"),
    (["--policy", "gt", "--num-objects", "3,1"], "--num-objects"),
    (["--policy", "gt", "--masks", "segment"], "--masks"),
    (["--policy", "gt", "--rotation-search"], "--rotation-search"),
    (["--policy", "gt", "--no-rotation-search"], "--rotation-search"),
    (["--policy", "gt", "--resamples", "4"], "--resamples"),
    (["--policy", "ssp", "--resamples", "0"], "--resamples"),
    (["--policy", "ssp", "--checkpoint", "/nonexistent/model.pt"], "--checkpoint"),
    (["--policy", "gt", "--seed", "-1"], "--seed"),
    (["--policy", "gt", "--categories", "can,mug,can"], "can given twice"),
    (["--policy", "ssp", "--device", "foo"], "--device"),
    (["--policy", "ssp", "--device", "cuda"], "--device"),
])
def test_bad_arguments_one_line_exit_2(tmp_path, capsys, args, needle):
    rollout = _rollout_module()
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        rollout.main(args + (["--out", str(out)] if "--out" not in args else []))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0], err
    assert not out.exists()  # a refused run creates nothing


def test_unwritable_out_and_broken_checkpoint(tmp_path, capsys):
    rollout = _rollout_module()
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as e:
        rollout.main(["--policy", "gt", "--out", str(blocker / "sub")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        rollout.main(["--policy", "ssp", "--checkpoint", str(broken), "--out", str(out), "--episodes", "1"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(broken) in err[0]
    assert not out.exists()


def test_a_rerun_into_the_same_folder_leaves_no_stale_output(tmp_path):
    rollout = _rollout_module()
    out = tmp_path / "out"
    (out / "failures").mkdir(parents=True)
    stale = out / "failures" / "can_seed99_missed.png"
    stale.write_bytes(b"an earlier run's picture")
    mine = out / "failures" / "notes.txt"  # not the benchmark's: kept
    mine.write_text("x")
    (out / "sweep.png").write_bytes(b"an earlier sweep")
    summary = rollout.main(["--policy", "gt", "--episodes", "1", "--categories", "can", "--num-objects", "1,1",
                            "--image-size", "96x72", "--out", str(out)])
    assert not stale.exists() and mine.exists() and not (out / "sweep.png").exists()
    assert (out / "success.png").is_file()
    assert sorted(f.name for f in (out / "failures").glob("*.png")) == sorted(summary["failure_images"])


def test_failure_image_puts_a_robot_view_of_another_size_beside_the_camera_image():
    import cv2

    obs = {"rgb": np.zeros((120, 160, 3), np.uint8), "K": np.array([[140.0, 0, 80], [0, 140, 60], [0, 0, 1]]),
           "camera_pose": np.eye(4), "target_pixel": np.array([80, 60])}
    action = np.array([0.0, 0.0, 0.5, 0, 0, 0, 1, 0.04])
    rec = {"category": "can", "seed": 1, "failure_reason": "missed", "template": "body_top", "planner": "ok"}
    png = benchmark.failure_image(obs, action, np.full((240, 320, 3), 200, np.uint8), rec)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160 + 160, 3) and img[60, 240].min() == 200
