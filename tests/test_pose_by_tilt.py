"""scripts/pose_by_tilt.py: upright and toppled objects apart, shares of objects within 10 deg 5 cm."""
import json

import numpy as np
from scipy.spatial.transform import Rotation

from simdata import nocs_io
from _scripts import load_script  # noqa: E402

pose_by_tilt = load_script("pose_by_tilt")


def _rt(R, t, s=0.2):
    m = np.eye(4)
    m[:3, :3] = s * R
    m[:3, 3] = t
    return m


def _frame(toppled_error_deg: float) -> dict:
    """Camera looking down 45 deg at a table: two upright cans, one toppled bottle."""
    view = Rotation.from_euler("x", -135, degrees=True)  # world y up -> camera
    lying = view * Rotation.from_euler("z", 90, degrees=True)
    turned = view * Rotation.from_euler("y", 30, degrees=True)
    gt_R = [view.as_matrix(), turned.as_matrix(), lying.as_matrix()]
    ts = [np.array([x, 0.0, 1.0]) for x in (-0.2, 0.0, 0.2)]
    pred_R = gt_R[:2] + [(lying * Rotation.from_euler("x", toppled_error_deg, degrees=True)).as_matrix()]
    ids = np.array([4, 4, 1])
    return {"gt_class_ids": ids, "gt_bboxes": np.tile(np.array([10, 10, 50, 50], np.int32), (3, 1)),
            "gt_RTs": np.stack([_rt(R, t) for R, t in zip(gt_R, ts)]),
            "gt_scales": np.full((3, 3), 0.5),
            "gt_handle_visibility": np.ones(3, int), "pred_class_ids": ids,
            "pred_bboxes": np.tile(np.array([10, 10, 50, 50], np.int32), (3, 1)),
            "pred_RTs": np.stack([_rt(R, t) for R, t in zip(pred_R, ts)]),
            "pred_scales": np.full((3, 3), 0.5),
            "pred_scores": np.ones(3)}


def test_toppled_objects_are_counted_apart(tmp_path, capsys):
    folder = tmp_path / "results"
    nocs_io.write_pickle(folder / "results_test_00000_0000.pkl", _frame(90.0))
    nocs_io.write_pickle(folder / "results_test_00000_0001.pkl", _frame(3.0))
    out = tmp_path / "tilt.json"
    assert pose_by_tilt.main(["--results", str(folder), "--json", str(out)]) == 0
    table = json.loads(out.read_text())["classes"]
    assert table["can"]["upright"] == {"n": 4, "10deg5cm": 1.0, "5deg5cm": 1.0}
    assert table["bottle"]["toppled"] == {"n": 2, "10deg5cm": 0.5, "5deg5cm": 0.5}
    assert table["bottle"]["upright"]["n"] == 0
    assert "| bottle | 0 | - | 2 | 50.0 | 50.0 |" in capsys.readouterr().out


def test_bad_arguments_are_named(tmp_path, capsys):
    assert pose_by_tilt.main(["--results", str(tmp_path / "none")]) == 2
    assert "--results" in capsys.readouterr().err
    assert pose_by_tilt.main(["--results", str(tmp_path), "--tilt-deg", "0"]) == 2
    assert "--tilt-deg" in capsys.readouterr().err
    assert pose_by_tilt.main(["--results", str(tmp_path), "--json", str(tmp_path)]) == 2  # a folder
    assert "--json" in capsys.readouterr().err


def test_a_missed_object_counts_in_its_tilt_group(tmp_path):
    """A ground truth without a prediction of its class is a miss in its own (upright or toppled)
    group, not only under "all": the groups' counts add up to all."""
    frame = _frame(3.0)
    keep = np.array([0, 1])  # the toppled bottle has no prediction
    for k in ("pred_class_ids", "pred_bboxes", "pred_RTs", "pred_scales", "pred_scores"):
        frame[k] = frame[k][keep]
    folder = tmp_path / "results"
    nocs_io.write_pickle(folder / "results_test_00000_0000.pkl", frame)
    out = tmp_path / "tilt.json"
    assert pose_by_tilt.main(["--results", str(folder), "--json", str(out)]) == 0
    bottle = json.loads(out.read_text())["classes"]["bottle"]
    assert bottle["toppled"] == {"n": 1, "10deg5cm": 0.0, "5deg5cm": 0.0}
    assert bottle["upright"]["n"] + bottle["toppled"]["n"] == bottle["all"]["n"] == 1
