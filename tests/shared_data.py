"""Files of the shared folder beside the repository (``../shared``, or ``$SSP_SHARED_DIR``), which a
clone does not have.

Tests that check a reader against them skip when they are absent: they are independent evidence
(a frame rendered outside the project, SPD's mean shapes), not part of the project.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

_REPO = Path(__file__).resolve().parents[1]


def _main_checkout(repo: Path) -> Path:
    """The checkout a git worktree belongs to (its ``.git`` file names ``<main>/.git/worktrees/<name>``)."""
    git = repo / ".git"
    if git.is_file():
        text = git.read_text().strip()
        if text.startswith("gitdir:"):
            gitdir = Path(text[len("gitdir:"):].strip())
            for parent in gitdir.parents:
                if parent.name == ".git":
                    return parent.parent
    return repo


def _candidates() -> list[Path]:
    """``$SSP_SHARED_DIR``, then ``../shared`` beside the repository (or beside the checkout a worktree belongs to)."""
    env = os.environ.get("SSP_SHARED_DIR")
    return ([Path(env)] if env else []) + [_REPO.parent / "shared", _main_checkout(_REPO).parent / "shared"]


_CANDIDATES = _candidates()
SHARED = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])

#: One CAMERA-layout frame with known poses (see its README.md).
NOCS_FIXTURE = SHARED / "fixtures" / "nocs_camera_frame"

needs_nocs_fixture = pytest.mark.skipif(
    not NOCS_FIXTURE.is_dir(), reason=f"{NOCS_FIXTURE} not present (the shared folder beside the repository)")
