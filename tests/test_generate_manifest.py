"""Generation output is pinned: a tiny generated set, hashed file by file, must match the manifest
stored in tests/data/generate_manifest.json (colour included), and two fresh processes (one worker,
two workers) must write the same bytes.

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


def test_generated_bytes_match_the_manifest_and_do_not_depend_on_the_process(tmp_path):
    _generate(tmp_path / "one", workers=1)
    _generate(tmp_path / "two", workers=2)
    one, two = digest(tmp_path / "one"), digest(tmp_path / "two")
    assert any(name.endswith("_color.png") for name in one)
    differ = sorted(k for k in one.keys() | two.keys() if one.get(k) != two.get(k))
    assert not differ, f"two fresh processes wrote different bytes: {differ}"
    stored = json.loads(MANIFEST.read_text())["files"]
    changed = sorted(k for k in stored.keys() | one.keys() if stored.get(k) != one.get(k))
    assert not changed, (f"generated files differ from {MANIFEST.name} (if intended, refresh it as the "
                         f"module docstring says): {changed}")


def _refresh() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "set"
        _generate(out, workers=1)
        files = digest(out)
    MANIFEST.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": "scripts/generate_scenes.py " + " ".join(ARGS) + " --config (CONFIG in this test)",
           "files": files}
    MANIFEST.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {MANIFEST} ({len(files)} files)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--refresh"]:
        sys.exit(f"usage: {sys.argv[0]} --refresh")
    _refresh()
