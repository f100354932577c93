"""scripts/campaign_capacity.sh refuses bad stage settings with one line and exit status 2, before
generating or training anything."""
import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "campaign_capacity.sh"


@pytest.mark.parametrize("env, word", [({"SCENES": "150"}, "SCENES"), ({"SCENES": "x"}, "SCENES"),
                                       ({"STEPS": "10"}, "STEPS"), ({"SEED": "-1"}, "SEED"),
                                       ({"INIT": "no_such.pt"}, "INIT"), ({"VAL_DATA": "."}, "VAL_DATA")])
def test_bad_stage_settings_are_one_line_exit_2(tmp_path, env, word):
    out = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "data"), str(tmp_path / "runs")],
                         env={**os.environ, "PY": "false", **env}, capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0]
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()
