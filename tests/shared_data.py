"""Files of the shared folder beside the repository, which a clone does not have.

Tests that check a reader against them skip when they are absent: they are independent evidence
(a frame rendered outside the project, SPD's mean shapes), not part of the project.
"""
from __future__ import annotations

from pathlib import Path

import pytest

_CANDIDATES = (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared"))
SHARED = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])

#: One CAMERA-layout frame with known poses (see its README.md).
NOCS_FIXTURE = SHARED / "fixtures" / "nocs_camera_frame"

needs_nocs_fixture = pytest.mark.skipif(
    not NOCS_FIXTURE.is_dir(), reason=f"{NOCS_FIXTURE} not present (the shared folder beside the repository)")
