"""ssp_pose.infer: the Predictor on generated frames with a tiny random-init model (fp16 and fp32
checkpoints), the training dataset's point sampling, batching, both pose paths, the NOCS
interchange arrays, and bad input / bad checkpoints."""
from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import ssp_pose
from simdata import categories, nocs_io
from simdata.camera import backproject
from ssp_pose.data.dataset import PoseDataset
from simdata.generate import GenerateConfig, run
from ssp_pose.config import Config
from ssp_pose.evaluate import get_3d_bbox, transform_coordinates_3d
from ssp_pose import ensemble, infer
from ssp_pose.infer import Predictor, predictions_to_nocs, sample_points
from ssp_pose.model import SSPPose

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SMALL = {"scene": {"image_width": 320, "image_height": 240, "intrinsics": [288.75, 288.75, 159.5, 119.5],
                   "num_objects": [4, 6]}}
K = np.array([[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer_data")
    run(root, num_scenes=1, frames_per_scene=2, seed=0, split="test",
        config=GenerateConfig.from_dict(SMALL), progress=False)
    return root


def load_frame(root: Path, frame: int = 0):
    prefix = root / "CAMERA" / "test" / "00000" / f"{frame:04d}"
    rgb = np.ascontiguousarray(cv2.imread(f"{prefix}_color.png")[:, :, ::-1])
    depth = nocs_io.read_depth(f"{prefix}_depth.png")
    mask = nocs_io.read_mask(f"{prefix}_mask.png")
    label = nocs_io.read_label(f"{prefix}_label.pkl")
    masks = np.stack([mask == i for i in label["instance_ids"]])
    return rgb, depth, masks, np.asarray(label["class_ids"]), label, mask


def tiny_config() -> Config:
    return Config.from_yaml(CONFIGS / "tiny.yaml")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = tiny_config()
    return SSPPose(cfg).eval(), cfg


@pytest.fixture(scope="module")
def tiny_nocs_path():
    torch.manual_seed(1)
    cfg = Config.from_dict({"name": "A2-tiny", "model": {**_tiny_model_dict(), "direct": False,
                                                         "sym_recon": False},
                            "loss": {"sym_loss": False, "removal": False}})
    return SSPPose(cfg).eval(), cfg


def _tiny_model_dict() -> dict:
    d = tiny_config().to_dict()["model"]
    return {k: d[k] for k in ("n_points", "n_prior_points", "gcn_widths", "pose_widths", "recon_widths",
                              "deform_widths", "match_widths", "dropout")}


def check_rotation(R):
    R = np.asarray(R)
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert abs(np.linalg.det(R) - 1) < 1e-5


# --------------------------------------------------------------------------------------------

def test_lazy_export():
    assert ssp_pose.Predictor is Predictor


def test_fp16_checkpoint_predicts_valid_poses_one_per_mask(data, tiny, tmp_path):
    model, cfg = tiny
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    path = tmp_path / "final.pt"
    torch.save({"config": cfg.to_dict(), "model": half, "step": 20}, path)
    pred = Predictor.from_checkpoint(path)
    assert all(p.dtype == torch.float32 for p in pred.model.parameters())
    rgb, depth, masks, ids, label, mask_img = load_frame(data)
    out = pred.predict(rgb, depth, masks, ids, K)
    assert len(out) == len(masks) == 4
    for k, r in enumerate(out):
        check_rotation(r["R"])
        assert r["valid"] and r["score"] == 1.0 and r["class_id"] == ids[k]
        assert np.all(r["size"] > 0) and r["t"].shape == (3,)
        np.testing.assert_array_equal(r["bbox"], nocs_io.mask_bbox(mask_img, label["instance_ids"][k]))
        # Units: the near-zero initial residuals put t at the observed points' centroid (metres,
        # not millimetres) and the size at the category's mean (metres).
        centroid = backproject(depth / 1000.0, K, masks[k]).mean(axis=0)
        assert np.linalg.norm(r["t"] - centroid) < 0.03, (r["t"], centroid)
        np.testing.assert_allclose(r["size"], categories.MEAN_SIZES_M[ids[k] - 1], atol=0.02)

    # The fp16 checkpoint gives what the float32 model with half-rounded weights gives.
    rounded = SSPPose(cfg)
    rounded.load_state_dict({k: v.float() for k, v in half.items()})
    ref = Predictor.from_model(rounded, cfg).predict(rgb, depth, masks, ids, K)
    for a, b in zip(out, ref):
        np.testing.assert_allclose(a["R"], b["R"], atol=1e-6)
        np.testing.assert_allclose(a["t"], b["t"], atol=1e-6)


def test_points_are_sampled_exactly_as_the_training_dataset(data):
    ds = PoseDataset(data, "CAMERA", "test", n_points=256)
    for i in range(len(ds)):
        f = int(ds.instances["frame"][i])
        prefix = data / ds.frames[f]
        depth = nocs_io.read_depth(f"{prefix}_depth.png")
        mask = nocs_io.read_mask(f"{prefix}_mask.png") == ds.instances["instance_id"][i]
        # PoseDataset draws sample i of epoch 0 from default_rng([seed, epoch, i]).
        pts = sample_points(depth, mask, ds.K, 256, np.random.default_rng([0, 0, i]))
        np.testing.assert_array_equal(pts, ds[i]["points"])


def test_sampling_with_and_without_replacement(data):
    _, depth, masks, _, _, _ = load_frame(data)
    pts = sample_points(depth, masks[0], K, 200, np.random.default_rng(0))
    assert len(np.unique(pts, axis=0)) == 200  # more pixels than points: no repeats
    small = np.zeros_like(masks[0])
    ys, xs = np.nonzero(masks[0] & (depth > 0))
    small[ys[:10], xs[:10]] = True
    pts = sample_points(depth, small, K, 64, np.random.default_rng(0))
    ref = backproject(depth / 1000.0, K, small).astype(np.float32)
    assert pts.shape == (64, 3) and len(np.unique(pts, axis=0)) <= 10
    assert all(np.any(np.all(np.isclose(ref, p), axis=1)) for p in pts)


def _count_calls(module, names):
    counts = {n: 0 for n in names}
    hooks = []
    for n in names:
        sub = getattr(module, n)
        if sub is not None:
            hooks.append(sub.register_forward_hook(lambda *_, n=n: counts.__setitem__(n, counts[n] + 1)))
    return counts, hooks


@pytest.mark.parametrize("which", ["tiny", "tiny_nocs_path"])
def test_batched_equals_per_instance_in_one_forward(data, which, request):
    model, cfg = request.getfixturevalue(which)
    pred = Predictor.from_model(model, cfg)
    rgb, depth, masks, ids, _, _ = load_frame(data, 1)
    names = ("encoder", "pose_head", "recon_head", "deform_head", "match_head")
    counts, hooks = _count_calls(model, names)
    try:
        batched = pred.predict(rgb, depth, masks, ids, K)
    finally:
        for h in hooks:
            h.remove()
    if cfg.model.direct:  # encoder on the observed points and the pose head, once for all
        assert counts == {"encoder": 1, "pose_head": 1, "recon_head": 0, "deform_head": 0, "match_head": 0}
    else:  # encoder on points and on priors, deformation + matching, once for all
        assert counts == {"encoder": 2, "pose_head": 0, "recon_head": 0, "deform_head": 1, "match_head": 1}
    for k in (0, len(masks) - 1):
        single = pred.predict(rgb, depth, masks[k:k + 1], ids[k:k + 1], K)[0]
        # Float32 batched kernels differ from single ones in the last bits; Umeyama on the
        # random-init network's near-degenerate NOCS amplifies that a little.
        tol = 1e-5 if cfg.model.direct else 1e-3
        for key in ("R", "t", "size"):
            np.testing.assert_allclose(batched[k][key], single[key], atol=tol, rtol=tol)
        check_rotation(single["R"])
    # Same call, same result; reversed order, reversed results.
    again = pred.predict(rgb, depth, masks[::-1].copy(), ids[::-1].copy(), K)[::-1]
    for a, b in zip(batched, again):
        np.testing.assert_allclose(a["t"], b["t"], atol=1e-5)


def test_nocs_path_gives_umeyama_pose_and_prior_size(data, tiny_nocs_path):
    model, cfg = tiny_nocs_path
    rgb, depth, masks, ids, _, _ = load_frame(data)
    out = Predictor.from_model(model, cfg).predict(rgb, depth, masks, ids, K)
    assert len(out) == len(masks)
    for r in out:
        check_rotation(r["R"])
        assert {"scale", "nocs_size", "success"} <= set(r)
        np.testing.assert_allclose(r["size"], r["nocs_size"] * r["scale"], rtol=1e-6)
        assert np.all(r["size"] > 0)


def test_too_few_depth_points_gives_an_invalid_result(data, tiny):
    model, cfg = tiny
    rgb, depth, masks, ids, _, _ = load_frame(data)
    few = np.zeros_like(masks[0])
    ys, xs = np.nonzero(masks[0] & (depth > 0))
    few[ys[:5], xs[:5]] = True
    empty = np.zeros_like(masks[0])
    m = np.stack([masks[1], few, empty])
    cls = np.array([ids[1], 6, 1])
    out = Predictor.from_model(model, cfg).predict(rgb, depth, m, cls, K, scores=[0.7, 0.9, 0.8])
    assert [r["valid"] for r in out] == [True, False, False]
    assert [r["score"] for r in out] == [pytest.approx(0.7), 0.0, 0.0]
    np.testing.assert_array_equal(out[1]["R"], np.eye(3))
    np.testing.assert_allclose(out[1]["size"], categories.MEAN_SIZES_M[5])
    np.testing.assert_allclose(out[1]["t"], backproject(depth / 1000.0, K, few).mean(axis=0))
    np.testing.assert_array_equal(out[2]["t"], np.zeros(3))
    np.testing.assert_array_equal(out[2]["bbox"], [0, 0, 1, 1])
    arrays = predictions_to_nocs(out)
    assert not np.any(np.all(arrays["pred_bboxes"] == 0, axis=1))
    # The valid instance is unaffected by its invalid neighbours.
    alone = Predictor.from_model(model, cfg).predict(rgb, depth, masks[1:2], ids[1:2], K)[0]
    np.testing.assert_allclose(out[0]["t"], alone["t"], atol=1e-6)


def test_nocs_arrays_fold_the_scale_and_keep_the_metric_box():
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    preds = [{"R": R, "t": np.array([0.1, -0.05, 0.8]), "size": np.array([0.08, 0.2, 0.09]),
              "score": 0.5, "class_id": 1, "bbox": np.array([10, 20, 30, 40])},
             {"R": np.eye(3), "t": np.array([0.0, 0.0, 1.0]), "size": np.array([0.3, 0.2, 0.3]),
              "score": 1.0, "class_id": 5, "bbox": np.array([1, 2, 3, 4])}]
    a = predictions_to_nocs(preds)
    assert a["pred_RTs"].shape == (2, 4, 4) and a["pred_scales"].shape == (2, 3)
    np.testing.assert_array_equal(a["pred_class_ids"], [1, 5])
    np.testing.assert_allclose(a["pred_scores"], [0.5, 1.0])
    np.testing.assert_array_equal(a["pred_bboxes"], [[10, 20, 30, 40], [1, 2, 3, 4]])
    for p, RT, sc in zip(preds, a["pred_RTs"], a["pred_scales"]):
        s = np.linalg.norm(p["size"])
        assert np.cbrt(np.linalg.det(RT[:3, :3])) == pytest.approx(s)
        assert np.linalg.norm(sc) == pytest.approx(1.0)
        np.testing.assert_array_equal(RT[3], [0, 0, 0, 1])
        # Independent: metric corners R (+-size / 2) + t equal the interchange box.
        signs = np.array([[x, y, z] for y in (1, -1) for x in (1, -1) for z in (1, -1)])
        corners = (signs * p["size"] / 2) @ p["R"].T + p["t"]
        np.testing.assert_allclose(transform_coordinates_3d(get_3d_bbox(sc), RT).T, corners, atol=1e-12)


def test_bad_inputs_raise_value_errors_naming_the_argument(data, tiny):
    model, cfg = tiny
    pred = Predictor.from_model(model, cfg)
    rgb, depth, masks, ids, _, _ = load_frame(data)
    cases = [
        (dict(depth_mm=depth.astype(np.float32)), "depth_mm"),
        (dict(rgb=rgb[:-1]), "rgb"),
        (dict(rgb=rgb.astype(np.float32)), "rgb"),
        (dict(masks=masks.astype(np.uint8)), "masks"),
        (dict(masks=masks[:, :-1]), "masks"),
        (dict(masks=masks[0]), "masks"),
        (dict(class_ids=ids[:-1]), "class_ids"),
        (dict(class_ids=np.where(np.arange(len(ids)) == 0, 0, ids)), "class_ids"),
        (dict(class_ids=np.full(len(ids), 7)), "class_ids"),
        (dict(class_ids=ids.astype(float)), "class_ids"),
        (dict(K=np.eye(4)), "K"),
        (dict(scores=[1.0]), "scores"),
    ]
    base = dict(rgb=rgb, depth_mm=depth, masks=masks, class_ids=ids, K=K)
    for change, name in cases:
        with pytest.raises(ValueError, match=name):
            pred.predict(**{**base, **change})
    assert pred.predict(rgb, depth, masks[:0], ids[:0], K) == []
    with pytest.raises(ValueError, match="n_points"):
        Predictor.from_model(model, cfg, n_points=8)


def test_bad_checkpoints_raise_value_errors_naming_the_file(tiny, tmp_path):
    model, cfg = tiny
    missing = tmp_path / "nope.pt"
    with pytest.raises(ValueError, match="nope.pt"):
        Predictor.from_checkpoint(missing)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ValueError, match="corrupt.pt"):
        Predictor.from_checkpoint(corrupt)
    truncated = tmp_path / "truncated.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:2000])
    with pytest.raises(ValueError, match="truncated.pt"):
        Predictor.from_checkpoint(truncated)
    no_model = tmp_path / "no_model.pt"
    torch.save({"config": cfg.to_dict()}, no_model)
    with pytest.raises(ValueError, match="no_model.pt.*'model'"):
        Predictor.from_checkpoint(no_model)
    wrong = tmp_path / "wrong.pt"  # D-tiny weights under an A1-tiny config (no prior heads)
    a1 = {**cfg.to_dict(), "model": {**cfg.to_dict()["model"], "prior": False, "sym_recon": False},
          "loss": {**cfg.to_dict()["loss"], "sym_loss": False, "removal": False}}
    torch.save({"config": a1, "model": model.state_dict()}, wrong)
    with pytest.raises(ValueError, match="wrong.pt.*unexpected"):
        Predictor.from_checkpoint(wrong)
    bad_cfg = tmp_path / "bad_cfg.pt"
    torch.save({"config": {"model": {"n_pointz": 3}}, "model": model.state_dict()}, bad_cfg)
    with pytest.raises(ValueError, match="bad_cfg.pt.*n_pointz"):
        Predictor.from_checkpoint(bad_cfg)


def test_rotation_search_changes_only_unsure_instances(data, tiny, monkeypatch):
    import copy

    import ssp_pose.infer as infer_module
    from ssp_pose.search import CONF_BELOW

    model, cfg = copy.deepcopy(tiny[0]), tiny[1]
    with torch.no_grad():  # a confidence that varies with the input (at init it is 0.5 everywhere)
        conf_row = model.pose_head.rot_y["global"][-1]
        conf_row.weight[0] = 1e6 * torch.randn(conf_row.weight.shape[1], generator=torch.Generator().manual_seed(3))
        conf_row.bias[0] = 0.4  # some instances above the search threshold, some below
    rgb, depth, masks, ids, _, _ = load_frame(data)
    plain = Predictor.from_model(model, cfg, rotation_search=False).predict(rgb, depth, masks, ids, K)
    calls, real = [], infer_module.search_uncertain

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append((args[3]["conf_y"].reshape(-1).clone(), out["searched"].clone()))
        return out

    monkeypatch.setattr(infer_module, "search_uncertain", spy)
    predictor = Predictor.from_model(model, cfg, rotation_search=True)
    assert predictor._prior is not None  # the end choice's category priors are loaded
    searched = predictor.predict(rgb, depth, masks, ids, K)
    again = predictor.predict(rgb, depth, masks, ids, K)
    (conf, used), _ = calls
    assert used.any() and not used.all()
    assert not used[conf >= CONF_BELOW].any()
    assert all(r["valid"] for r in plain)  # so the network batch is the masks in order
    for k, (a, b, c) in enumerate(zip(plain, searched, again)):
        check_rotation(b["R"])
        if used[k]:  # the search's answer reaches the result
            assert not np.allclose(a["R"], b["R"], atol=1e-6)
        np.testing.assert_array_equal(b["R"], c["R"])  # deterministic
        if not used[k]:
            np.testing.assert_allclose(a["R"], b["R"], atol=1e-6)
            np.testing.assert_allclose(a["t"], b["t"], atol=1e-6)
        np.testing.assert_allclose(a["size"], b["size"], atol=1e-6)


def test_rotation_search_needs_the_pose_head(tiny, tiny_nocs_path):
    assert Predictor.from_model(*tiny).rotation_search is True  # the default with the pose head
    assert Predictor.from_model(*tiny, rotation_search=False).rotation_search is False
    model, cfg = tiny_nocs_path
    assert Predictor.from_model(model, cfg).rotation_search is False  # and without it
    with pytest.raises(ValueError, match="rotation_search"):
        Predictor.from_model(model, cfg, rotation_search=True)
    with pytest.raises(ValueError, match="rotation_search"):
        Predictor.from_model(model, cfg, rotation_search="yes")


def test_resamples_average_the_draws_of_one_forward(data, tiny, monkeypatch):
    import ssp_pose.infer as infer_module
    from ssp_pose.ensemble import average_draws

    model, cfg = tiny
    rgb, depth, masks, ids, _, _ = load_frame(data)
    plain = Predictor.from_model(model, cfg, refine="none").predict(rgb, depth, masks, ids, K)
    one = Predictor.from_model(model, cfg, resamples=1, refine="none").predict(rgb, depth, masks, ids, K)
    for a, b in zip(plain, one):  # one draw is the plain prediction, bit for bit
        for key in ("R", "t", "size"):
            np.testing.assert_array_equal(a[key], b[key])
    seen = []

    def spy(out, class_ids, k, **kwargs):
        seen.append(({key: v.copy() for key, v in out.items()}, np.asarray(class_ids).copy(), k))
        return average_draws(out, class_ids, k, **kwargs)

    monkeypatch.setattr(infer_module, "average_draws", spy)
    predictor = Predictor.from_model(model, cfg, resamples=3, refine="none")  # the network's answers
    counts, hooks = _count_calls(model, ("encoder", "pose_head"))
    try:
        three = predictor.predict(rgb, depth, masks, ids, K)
    finally:
        for h in hooks:
            h.remove()
    assert counts == {"encoder": 1, "pose_head": 1}  # every draw of every instance in one forward
    (draws, seen_ids, k), = seen
    assert k == 3 and all(r["valid"] for r in plain)
    np.testing.assert_array_equal(seen_ids, ids)
    assert draws["R"].shape == (3 * len(masks), 3, 3)
    want = average_draws(draws, ids, 3)
    for i, (a, b) in enumerate(zip(plain, three)):
        np.testing.assert_allclose(draws["t"][3 * i], a["t"], atol=1e-6)  # draw 0 is the plain one
        assert not np.allclose(draws["t"][3 * i + 1], a["t"], atol=1e-7)  # the others are new draws
        for key in ("R", "t", "size"):
            np.testing.assert_allclose(b[key], want[key][i], atol=1e-9)
        check_rotation(b["R"])
    again = predictor.predict(rgb, depth, masks, ids, K)
    for a, b in zip(three, again):
        np.testing.assert_array_equal(a["R"], b["R"])  # deterministic
    for k in (0, len(masks) - 1):  # an instance's draws do not depend on the other instances
        single = predictor.predict(rgb, depth, masks[k:k + 1], ids[k:k + 1], K)[0]
        for key in ("R", "t", "size"):
            np.testing.assert_allclose(single[key], three[k][key], atol=1e-5)


def test_resamples_on_the_nocs_path_and_bad_values(data, tiny, tiny_nocs_path, monkeypatch):
    model, cfg = tiny_nocs_path
    rgb, depth, masks, ids, _, _ = load_frame(data)
    plain = Predictor.from_model(model, cfg, refine="none").predict(rgb, depth, masks, ids, K)
    # Two draws of a random-init model disagree by more than the inlier angle: the medoid, the first
    # draw, is then kept alone, the plain answer. Every draw kept, the answers are the draws' means.
    monkeypatch.setattr(infer, "average_draws", functools.partial(ensemble.average_draws, inlier_deg=180.0))
    out = Predictor.from_model(model, cfg, resamples=2, refine="none").predict(rgb, depth, masks, ids, K)
    for r, p in zip(out, plain):
        check_rotation(r["R"])
        assert {"scale", "nocs_size", "success"} <= set(r) and np.all(r["size"] > 0)
        np.testing.assert_allclose(r["size"], r["nocs_size"] * r["scale"], rtol=1e-9)
    assert any(not np.allclose(r["t"], p["t"], atol=1e-7) for r, p in zip(out, plain))
    for bad in (0, -1, True, 2.0, "4"):
        with pytest.raises(ValueError, match="resamples"):
            Predictor.from_model(*tiny, resamples=bad)
