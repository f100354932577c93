"""The README's quickstart runs as written (so the README cannot drift from the code), the README
stays a short page, and every console script of pyproject.toml names a ``main`` that imports."""
from __future__ import annotations

import importlib
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def quickstart_blocks() -> list[tuple[str, str]]:
    """(language, code) of each fenced block of the README's ``## Quickstart`` section, in order."""
    text = README.read_text()
    start = text.index("\n## Quickstart")
    end = text.find("\n## ", start + 1)
    section = text[start:end if end != -1 else len(text)]
    return re.findall(r"```(\w+)\n(.*?)```", section, re.S)


def commands(code: str) -> list[str]:
    """The shell commands of a bash block: its lines without comments and blank lines."""
    return [line for line in code.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_readme_is_a_short_page_with_a_quickstart():
    assert len(README.read_text().splitlines()) <= 300
    langs = [lang for lang, _ in quickstart_blocks()]
    assert langs.count("bash") == 1 and "python" in langs
    cmds = commands(dict(quickstart_blocks())["bash"])
    assert [c.split()[1] if c.startswith("python") else c.split(";")[-1].split()[1] for c in cmds] == [
        "scripts/generate_scenes.py", "scripts/predict.py", "scripts/rollout.py"]


@pytest.fixture()
def clone(tmp_path):
    """A working folder that looks like a fresh clone's root (its scripts/ and configs/), with
    ``python`` the interpreter running the tests and the project importable."""
    for name in ("scripts", "configs"):
        (tmp_path / name).symlink_to(ROOT / name)
    bin_dir = tmp_path / ".bin"
    bin_dir.mkdir()
    python = bin_dir / "python"  # a wrapper, not a link: a venv's interpreter finds its venv by its own path
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    python.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
               PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
                                                         if p]))
    return tmp_path, env


def test_the_quickstart_runs_as_written(clone):
    cwd, env = clone
    for lang, code in quickstart_blocks():
        if lang == "bash":
            for cmd in commands(code):
                done = subprocess.run(["bash", "-c", "set -eo pipefail; " + cmd], cwd=cwd, env=env,
                                      capture_output=True, text=True, timeout=300)
                assert done.returncode == 0, f"{cmd}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
        else:
            done = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                                  text=True, timeout=300)
            assert done.returncode == 0, f"{code}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    out = cwd / "out" / "quickstart"
    poses = json.loads((out / "predict" / "poses.json").read_text())
    assert poses["instances"] and any(i["valid"] for i in poses["instances"])
    summary = json.loads((out / "grasp" / "summary.json").read_text())
    assert sum(s["episodes"] for s in summary["per_category"].values()) == 3


def test_every_console_script_names_an_importable_main():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"ssp-generate", "ssp-predict", "ssp-train", "ssp-eval", "ssp-rollout"} <= set(scripts)
    for name, target in scripts.items():
        module, func = target.split(":")
        assert module.startswith("scripts.") and (ROOT / (module.replace(".", "/") + ".py")).is_file(), name
        assert callable(getattr(importlib.import_module(module), func)), name
