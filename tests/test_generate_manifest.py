"""Generation output is pinned: a tiny generated set, hashed file by file, must match the manifest
stored in tests/data/generate_manifest.json (colour included), and two fresh processes (one worker,
two workers) must write the same bytes.

Across machines the bytes need not agree: BLAS and SIMD kernels differ per CPU (AMD EPYC against
the Intel machine that wrote the first manifest), and a last-bit difference in a settled pose changes
a label's floats and a few pixels. So a file whose hash differs is held to its summary in the
manifest instead: a label's integers and names exactly and its floats to 1e-3 (1 mm, 1 mrad), an
image's per-channel mean to 0.25 levels and its non-zero pixel count to 0.5 %. An unintended change
(a renderer, noise or shape change) moves those far more; the lists, meta files and instance masks
must still match byte for byte. Where the bytes differ: numpy dispatches AVX-512 kernels for its
transcendental ufuncs where the CPU has them (this AMD EPYC has AVX2 only), OSMesa's llvmpipe
compiles its shaders for the host CPU; BLAS core types were ruled out (OPENBLAS_CORETYPE Haswell,
Zen, Sandybridge: the same bytes).

When a change alters the generated pixels or labels on purpose (a renderer or noise change, new
shape parameters), refresh the manifest and say why in the commit message:

    .venv/bin/python tests/test_generate_manifest.py --refresh

then review ``git diff tests/data/generate_manifest.json`` (which files changed is part of the
story: e.g. only ``*_color.png`` for an anti-aliasing change). ``meta.json`` is left out: it holds
the code version.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "tests" / "data" / "generate_manifest.json"
ARGS = ["--num-scenes", "2", "--frames-per-scene", "2", "--seed", "11", "--split", "val"]
# 160 x 120 (CAMERA25 intrinsics / 4), a small model pool, several spot and point lights per scene
# (two lights of one type are what once made colour differ between processes).
CONFIG = """\
scene:
  image_width: 160
  image_height: 120
  intrinsics: [144.375, 144.375, 79.5, 59.5]
  num_objects: [2, 4]
  num_distractors: [0, 1]
  instances_per_category: 3
  distractor_pool: 3
  num_lights: [2, 3]
  light_types: [spot, point]
"""


def _generate(out: Path, workers: int) -> None:
    config = out.parent / f"{out.name}.yaml"
    config.write_text(CONFIG)
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    cmd = [sys.executable, str(ROOT / "scripts" / "generate_scenes.py"), "--out", str(out), *ARGS,
           "--config", str(config), "--workers", str(workers), "--quiet"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]


def digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` except meta.json."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "meta.json"}


def summary(root: Path) -> dict[str, dict]:
    """Relative path -> tolerance-comparable content of every label and float-derived image."""
    import cv2
    import numpy as np

    from simdata import nocs_io

    out: dict[str, dict] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.name.endswith("_label.pkl"):
            label = nocs_io.read_label(p)
            doc = {}
            for k, v in sorted(label.items()):
                a = np.asarray(v)
                if a.dtype.kind == "f":
                    doc[k] = {"float": a.astype(float).ravel().tolist()}
                else:
                    doc[k] = {"exact": a.tolist() if a.dtype.kind in "iub" else [str(x) for x in a.ravel()]}
            out[rel] = {"label": doc}
        elif p.suffix == ".png" and not p.name.endswith("_mask.png"):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            a = img.reshape(img.shape[0], img.shape[1], -1).astype(np.float64)
            out[rel] = {"image": {"mean": a.mean(axis=(0, 1)).tolist(), "nonzero": int((a != 0).any(axis=2).sum()),
                                  "pixels": int(a.shape[0] * a.shape[1])}}
    return out


def _within(name: str, want: dict, got: dict) -> str | None:
    """None when ``got`` (a fresh summary) matches ``want`` (the manifest's), else why not."""
    import numpy as np

    if want.keys() != got.keys():
        return f"{name}: kind differs"
    if "label" in want:
        w, g = want["label"], got["label"]
        if w.keys() != g.keys():
            return f"{name}: label keys {sorted(g)} != {sorted(w)}"
        for k in w:
            if "exact" in w[k]:
                if w[k] != g[k]:
                    return f"{name}: label {k} differs"
            elif len(w[k]["float"]) != len(g[k].get("float", [])) or not np.allclose(
                    w[k]["float"], g[k]["float"], rtol=0, atol=1e-3):
                return f"{name}: label {k} differs by more than 1e-3"
        return None
    w, g = want["image"], got["image"]
    if w["pixels"] != g["pixels"] or len(w["mean"]) != len(g["mean"]):
        return f"{name}: image shape differs"
    if not np.allclose(w["mean"], g["mean"], rtol=0, atol=0.25):
        return f"{name}: mean {g['mean']} vs {w['mean']}"
    if abs(w["nonzero"] - g["nonzero"]) > 0.005 * w["pixels"]:
        return f"{name}: {g['nonzero']} non-zero pixels vs {w['nonzero']}"
    return None


def test_generated_bytes_match_the_manifest_and_do_not_depend_on_the_process(tmp_path):
    _generate(tmp_path / "one", workers=1)
    _generate(tmp_path / "two", workers=2)
    one, two = digest(tmp_path / "one"), digest(tmp_path / "two")
    assert any(name.endswith("_color.png") for name in one)
    differ = sorted(k for k in one.keys() | two.keys() if one.get(k) != two.get(k))
    assert not differ, f"two fresh processes wrote different bytes: {differ}"
    manifest = json.loads(MANIFEST.read_text())
    stored, summaries = manifest["files"], manifest["summaries"]
    assert stored.keys() == one.keys(), f"other files than {MANIFEST.name} lists: {sorted(stored.keys() ^ one.keys())}"
    fresh = summary(tmp_path / "one")
    changed = [k for k in sorted(stored) if stored[k] != one[k]]
    why = [k if k not in summaries else _within(k, summaries[k], fresh[k]) for k in changed]
    why = [w for w in why if w is not None]
    assert not why, (f"generated files differ from {MANIFEST.name} (if intended, refresh it as the "
                     f"module docstring says): {why}")


def test_the_manifest_tolerances_catch_a_change():
    """The summaries' tolerances are tight: a pose moved 2 mm, a colour shifted by a level, 400
    pixels lost are all reported; equal summaries pass."""
    want = {"label": {"translations": {"float": [0.1, 0.2, 0.3]}, "class_ids": {"exact": [1, 2]}}}
    assert _within("l", want, want) is None
    moved = {"label": {"translations": {"float": [0.102, 0.2, 0.3]}, "class_ids": {"exact": [1, 2]}}}
    assert "differs by more than" in _within("l", want, moved)
    other = {"label": {"translations": {"float": [0.1, 0.2, 0.3]}, "class_ids": {"exact": [1, 3]}}}
    assert "class_ids differs" in _within("l", want, other)
    img = {"image": {"mean": [100.0, 90.0, 80.0], "nonzero": 19000, "pixels": 19200}}
    assert _within("i", img, img) is None
    assert "mean" in _within("i", img, {"image": dict(img["image"], mean=[101.0, 90.0, 80.0])})
    assert "non-zero" in _within("i", img, {"image": dict(img["image"], nonzero=18800)})


def _refresh() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "set"
        _generate(out, workers=1)
        files, summaries = digest(out), summary(out)
    MANIFEST.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": "scripts/generate_scenes.py " + " ".join(ARGS) + " --config (CONFIG in this test)",
           "files": files, "summaries": summaries}
    MANIFEST.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {MANIFEST} ({len(files)} files)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--refresh"]:
        sys.exit(f"usage: {sys.argv[0]} --refresh")
    _refresh()
