"""The demo report (scripts/demo.py write_report) from a small set of inputs - a real evaluation of
two frames, small figures and two rollout summaries - without running the demo: report.md and the
self-contained report.html carry the same tables and figures, and report.html renders in headless
Chromium with every image loaded (skipped, saying why, when Chromium is not installed)."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from ssp_pose.evaluate import evaluate
from ssp_pose.plots import draw_pose_overlay, plot_precision_curves
from _scripts import load_script  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NEEDS_CHROMIUM = pytest.mark.skipif(
    CHROMIUM is None, reason="headless Chromium is not installed (Debian: apt-get install chromium; "
    "scripts/setup_env.sh installs it when run as root): the HTML report is not rendered")


def _load(name: str):
    return load_script(name)


demo = _load("demo")
eval_script = _load("eval")


def _png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def _result(rng, n: int) -> dict:
    """A result dict of n objects of classes 1..n whose predictions are near their ground truth."""
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, 3] = rng.uniform([-0.2, -0.1, 0.5], [0.2, 0.1, 0.9], size=(n, 3))
    gt[:, :3, :3] *= 0.2
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(0, 0.01, size=(n, 3))
    scales = np.tile([0.4, 0.8, 0.4], (n, 1))
    ids = np.arange(1, n + 1)
    return {"gt_class_ids": ids, "gt_RTs": gt, "gt_scales": scales, "gt_handle_visibility": np.ones(n),
            "pred_class_ids": ids, "pred_bboxes": np.tile([1, 1, 9, 9], (n, 1)), "pred_RTs": pred,
            "pred_scales": scales, "pred_scores": np.ones(n)}


def _summary(rate: float, n: int) -> dict:
    cats = {"can": {"success_rate": rate, "ci95": [0.1, 0.9], "episodes": n // 2},
            "mug": {"success_rate": rate / 2, "ci95": [0.0, 0.8], "episodes": n - n // 2}}
    return {"success_rate": rate, "ci95": [max(rate - 0.3, 0), min(rate + 0.3, 1)], "episodes": n,
            "per_category": cats, "failure_reasons": {"slipped": 1, "ik": 0}}


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    """The files the demo writes before its report, small."""
    out = tmp_path_factory.mktemp("demo")
    rng = np.random.default_rng(0)
    _png(out / "contact_sheet.png", rng.integers(0, 255, (96, 160, 3), dtype=np.uint8))
    _png(out / "scenes_preview.png", rng.integers(0, 255, (60, 160, 3), dtype=np.uint8))
    results = [_result(rng, 3), _result(rng, 2)]
    metrics = evaluate(results)
    plot_precision_curves(metrics, out / "eval" / "precision.png", dpi=40)
    K = np.array([[80.0, 0, 40], [0, 80, 30], [0, 0, 1]])
    for k, r in enumerate(results):
        img = draw_pose_overlay(np.zeros((60, 80, 3), np.uint8), K, r["gt_RTs"], r["gt_scales"],
                                r["pred_RTs"], r["pred_scales"])
        _png(out / "eval" / "overlays" / f"test_00000_000{k}.png", img)
    doc = eval_script.metrics_document(metrics, "GT masks", {})
    rollouts = {"gt": _summary(0.75, 4), "ssp+icp": _summary(0.5, 4)}
    for policy in rollouts:
        _png(out / f"rollout_{policy.replace('+', '_')}" / "success.png",
             rng.integers(0, 255, (40, 70, 3), dtype=np.uint8))
    md, page = demo.write_report(out, json.loads(json.dumps(doc)), rollouts, Path("ckpt.pt"))
    return out, md, page, doc, rollouts


EXPECTED_FIGURES = ["contact_sheet.png", "scenes_preview.png", "eval/precision.png",
                    "eval/overlays/test_00000_0000.png", "eval/overlays/test_00000_0001.png",
                    "rollout_gt/success.png", "rollout_ssp_icp/success.png"]


def test_markdown_and_html_come_from_the_same_sections(demo_out):
    out, md, page, doc, rollouts = demo_out
    text, markup = md.read_text(), page.read_text()
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text) == EXPECTED_FIGURES
    srcs = re.findall(r'<img src="([^"]+)"', markup)
    assert len(srcs) == len(EXPECTED_FIGURES)
    for src, path in zip(srcs, EXPECTED_FIGURES):  # embedded: the page needs no other file
        assert src == demo._data_uri(out / path)
    for sec in demo.report_sections(out, doc, rollouts, Path("ckpt.pt")):
        assert f"## {sec.title}" in text and sec.text in text
        if sec.table:
            for row in sec.table[1]:
                assert "| " + " | ".join(row) + " |" in text
                for cell in row:
                    assert f">{cell.strip('*')}<" in markup.replace("&#x27;", "'")


def test_tables_hold_the_metrics_and_grasp_numbers(demo_out):
    _, md, page, doc, rollouts = demo_out
    text = md.read_text()
    mean = "| **mean** | " + " | ".join(f"{doc['mean'][m]:.1f}" for m in demo.METRICS) + " |"
    assert mean in text
    assert "| bottle | " in text and "| laptop | absent |" in text  # classes 1, 2, 3 only
    assert "| ssp+icp | 0.50 [0.20, 0.80] (n=4) | 0.50 | 0.25 | slipped 1 |" in text
    html = page.read_text()
    assert "<b>mean</b>" in html and "0.75 [0.45, 1.00] (n=4)" in html


def test_a_missing_plot_is_left_out_of_both(demo_out, tmp_path):
    out, _, _, doc, rollouts = demo_out
    shutil.copytree(out, tmp_path / "d")
    (tmp_path / "d" / "eval" / "precision.png").unlink()
    md, page = demo.write_report(tmp_path / "d", doc, rollouts, Path("ckpt.pt"))
    assert "precision.png" not in md.read_text()
    assert len(re.findall(r"<img ", page.read_text())) == len(EXPECTED_FIGURES) - 1


def render_in_chromium(page: Path, tmp_path: Path) -> dict:
    """Load ``page`` in headless Chromium; after the load event, each image's (complete,
    naturalWidth, naturalHeight) and the document's height in CSS pixels."""
    probe = ('<script>window.addEventListener("load",()=>{const p=document.createElement("pre");'
             'p.id="report-check";p.textContent=JSON.stringify({images:[...document.images].map('
             'i=>[i.complete,i.naturalWidth,i.naturalHeight]),height:document.documentElement.scrollHeight});'
             'document.body.appendChild(p);});</script>')
    checked = page.with_name("_checked_" + page.name)
    checked.write_text(page.read_text().replace("</body>", probe + "</body>"))
    proc = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--window-size=1200,900",
                           "--virtual-time-budget=10000", "--dump-dom", checked.as_uri()],
                          capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="report-check">(.*?)</pre>', proc.stdout)
    assert m, f"Chromium printed no check result (rc {proc.returncode}): {proc.stderr[-2000:]}"
    return json.loads(m.group(1).replace("&quot;", '"'))


@NEEDS_CHROMIUM
def test_report_html_renders_in_chromium_with_every_image(demo_out, tmp_path):
    _, _, page, _, _ = demo_out
    state = render_in_chromium(page, tmp_path)
    assert len(state["images"]) == len(EXPECTED_FIGURES)
    broken = [EXPECTED_FIGURES[k] for k, (done, w, h) in enumerate(state["images"]) if not (done and w > 0 and h > 0)]
    assert not broken
    assert 600 < state["height"] < 20000  # every section on one page, no runaway layout


@NEEDS_CHROMIUM
def test_the_chromium_check_sees_a_broken_image(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><img src="missing.png"><img src="data:image/png;base64,'
                    'iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="></body></html>')
    state = render_in_chromium(page, tmp_path)
    assert [w > 0 for _, w, _ in state["images"]] == [False, True]


@pytest.mark.parametrize("args, needle", [
    (["--scenes", "0"], "--scenes"),
    (["--frames", "11"], "--frames"),
    (["--episodes", "0"], "--episodes"),
    (["--seed", "-1"], "--seed"),
    (["--checkpoint", "nonexistent.pt"], "--checkpoint"),
])
def test_demo_refuses_bad_arguments_before_any_work(tmp_path, capsys, args, needle):
    out = tmp_path / "demo"
    with pytest.raises(SystemExit) as e:
        demo.main(["--out", str(out), *args])
    err = capsys.readouterr().err
    assert e.value.code == 2 and needle in err and err.count("\n") == 1, err
    assert not out.exists()
