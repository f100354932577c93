"""Test helpers: import a command of scripts/ (or bench/) as a module (they are files, not a
package); generate a few small frames with the real generator; one torch thread per test module
(``from _scripts import one_torch_thread``: an autouse fixture)."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str, module_name: str | None = None, folder: str = "scripts"):
    """``{folder}/{name}.py`` as a module (registered in ``sys.modules``: dataclasses look their
    module up while it loads), named ``module_name`` or ``{name}_script``."""
    module_name = module_name or f"{name}_script"
    spec = importlib.util.spec_from_file_location(module_name, ROOT / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = mod
    spec.loader.exec_module(mod)
    return mod


def generate_frames(root: Path, split: str, scenes: int, frames: int, seed: int) -> Path:
    """The real generator's 160 x 120 frames of one split into ``root/data``."""
    cfg = root / "gen.yaml"
    cfg.write_text("scene: {image_width: 160, image_height: 120, intrinsics: [144.375, 144.375, 79.5, 59.5]}\n")
    subprocess.run([sys.executable, str(ROOT / "scripts" / "generate_scenes.py"), "--out", str(root / "data"),
                    "--num-scenes", str(scenes), "--frames-per-scene", str(frames), "--seed", str(seed),
                    "--split", split, "--config", str(cfg), "--quiet"], check=True, capture_output=True)
    return root / "data"


def write_tiny_detector(path: Path, class_id: int, width: int = 4) -> Path:
    """A tiny detector checkpoint ({"width", "model"}) whose classifier names every region
    ``class_id`` (random convolutions, a last layer of biases only)."""
    import torch

    from ssp_pose.detect import build_classifier

    torch.manual_seed(0)
    model = build_classifier(width)
    last = model.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[class_id] = 5.0
        last.bias[-1] = 2.2  # predicted mask IoU ~0.9
    torch.save({"width": width, "model": model.state_dict()}, path)
    return path


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One torch thread for the module's tests: the CPU is shared, and more threads only contend."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
