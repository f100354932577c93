"""Test helper: import a command of scripts/ as a module (they are files, not a package)."""
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str, module_name: str | None = None):
    """``scripts/{name}.py`` as a module (registered in ``sys.modules``: dataclasses look their
    module up while it loads), named ``module_name`` or ``{name}_script``."""
    module_name = module_name or f"{name}_script"
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = mod
    spec.loader.exec_module(mod)
    return mod
