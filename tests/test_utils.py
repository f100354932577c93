"""simdata.utils: atomic writers, config loading with declared bounds, the checks vocabulary; and
the house rule that no module uses a ``_private`` name of another package."""
from __future__ import annotations

import ast
import builtins
import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from simdata.utils import atomic
from simdata.utils.atomic import (atomic_save, atomic_write_bytes, atomic_write_json, atomic_write_text,
                                  write_temp)
from simdata.utils.checks import (check_array, check_bool, check_choice, check_finite, check_integer,
                                  check_number, check_pair, check_shape, describe_interval)
from simdata.utils.config import Bounds, bounded, check_bounds, check_keys, field_bounds, from_dict

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(excinfo, *needles: str) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    return msg


# ----------------------------------------------------------------------------- atomic writers

def test_atomic_writers_create_and_replace(tmp_path):
    target = tmp_path / "sub" / "out.json"  # the folder does not exist yet
    assert atomic_write_json(target, {"a": 1, "b": [1.5, None]}) == target
    assert target.read_text() == '{\n "a": 1,\n "b": [\n  1.5,\n  null\n ]\n}\n'
    assert json.loads(target.read_text()) == {"a": 1, "b": [1.5, None]}
    atomic_write_text(target, "héllo")
    assert target.read_bytes() == "héllo".encode()
    atomic_write_bytes(target, bytearray(b"\x00\x01"), fsync=True)
    assert target.read_bytes() == b"\x00\x01"
    atomic_save(target, lambda f: np.save(f, np.arange(4)))
    np.testing.assert_array_equal(np.load(target), np.arange(4))
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.json"]  # no temporaries left


def test_replace_is_atomic_for_a_reader_holding_the_old_file(tmp_path):
    target = tmp_path / "labels.txt"
    target.write_text("old")
    with open(target) as reader:
        atomic_write_text(target, "new")
        assert reader.read() == "old"  # the old file was swapped out whole, never truncated
    assert target.read_text() == "new"


def test_failed_write_leaves_old_file_and_no_partial_file(tmp_path):
    target = tmp_path / "ckpt.pt"
    target.write_bytes(b"good")

    def dies_half_way(f):
        f.write(b"half a checkpoint")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        atomic_save(target, dies_half_way, fsync=True)
    assert target.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]

    fresh = tmp_path / "never.json"
    with pytest.raises(ValueError):  # strict JSON refuses NaN before anything is written
        atomic_write_json(fresh, {"x": math.nan}, allow_nan=False)
    assert not fresh.exists() and [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_failed_rename_removes_the_temporary(tmp_path, monkeypatch):
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")

    def no_rename(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(atomic.os, "replace", no_rename)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_temporaries_are_hidden_beside_the_target_with_plain_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        tmp = write_temp(tmp_path / "0003_color.png", lambda f: f.write(b"png"))
        out = atomic_write_bytes(tmp_path / "plain.bin", b"x")
    finally:
        os.umask(old)
    assert tmp.parent == tmp_path and tmp.name.startswith(".0003_color.png.")
    assert tmp.name.endswith(atomic.TMP_SUFFIX) and tmp.read_bytes() == b"png"
    assert (tmp.stat().st_mode & 0o777) == 0o644 and (out.stat().st_mode & 0o777) == 0o644


def test_nocs_io_re_exports_the_one_writer():
    from simdata import nocs_io

    assert nocs_io.atomic_write_bytes is atomic_write_bytes


# ----------------------------------------------------------------------------- checks

def test_check_number_bounds_and_types():
    assert check_number(1, "x", 0, 1) == 1.0 and isinstance(check_number(1, "x", 0, 1), float)
    assert check_number(np.float32(0.5), "x", 0, 1, hi_open=True) == 0.5
    assert check_integer(np.int64(3), "n", 1) == 3 and isinstance(check_integer(np.int64(3), "n", 1), int)
    assert check_number(-1e9, "z") == -1e9  # unbounded
    cases = [
        ((1.5, "p_upright", 0.0, 1.0), {}, "p_upright must be a number in [0.0, 1.0], got 1.5"),
        ((0.0, "timestep_s", 0.0, 0.02), {"lo_open": True}, "timestep_s must be a number in (0.0, 0.02], got 0.0"),
        ((1.0, "hole_fraction", 0.0, 1.0), {"hi_open": True}, "hole_fraction must be a number in [0.0, 1.0), got 1.0"),
        ((0.0, "baseline_m", 0.0), {"lo_open": True}, "baseline_m must be a number > 0.0, got 0.0"),
        ((True, "lr", 0.0), {}, "lr must be a number >= 0.0, got True"),
        (("1e-3", "lr", 0.0), {}, "lr must be a number >= 0.0, got '1e-3' (a string: YAML reads 1e-3 "
                                  "without a dot as a string, write 1.0e-3)"),
        (("fast", "lr", 0.0), {}, "lr must be a number >= 0.0, got 'fast'"),
        ((math.nan, "z"), {}, "z must be a finite number, got nan"),
        ((math.inf, "z", 0.0), {}, "z must be a number >= 0.0, got inf"),
        ((2.0, "subpixel", 1), {"integer": True}, "subpixel must be an integer >= 1, got 2.0"),
        ((0, "subpixel", 1), {"integer": True}, "subpixel must be an integer >= 1, got 0"),
    ]
    for args, kwargs, message in cases:
        with pytest.raises(ValueError) as e:
            check_number(*args, **kwargs)
        assert str(e.value) == message


def test_check_pair_bool_choice():
    assert check_pair([0.4, 1.5], "camera_distance_m", 0.1, 10.0) == (0.4, 1.5)
    assert check_pair((1.0, 6), "num_objects", 1, 6, integer=True) == (1, 6)
    for value, needle in [((2, 7), "in [1, 6]"), ((4, 2), "min <= max"), (3, "(min, max) pair"),
                          ((1, 2, 3), "(min, max) pair"), ((1.5, 2), "integers"), ((1, math.nan), "integers")]:
        with pytest.raises(ValueError) as e:
            check_pair(value, "num_objects", 1, 6, integer=True)
        _one_line_error(e, "num_objects", needle)
    assert check_bool(np.bool_(True), "direct") is True
    for bad in (1, "yes", None):
        with pytest.raises(ValueError) as e:
            check_bool(bad, "model.direct")
        _one_line_error(e, "model.direct must be true or false")
    assert check_choice("adam", "optimizer", ("ranger", "adam")) == "adam"
    with pytest.raises(ValueError) as e:
        check_choice("sgd", "train.optimizer", ("ranger", "adam"))
    assert str(e.value) == "train.optimizer must be one of ['ranger', 'adam'], got 'sgd'"
    with pytest.raises(ValueError):
        check_choice(["adam"], "optimizer", ("adam",))  # unhashable: refused, not a TypeError


def test_check_shape_finite_array():
    torch = pytest.importorskip("torch")
    assert check_shape(torch.zeros(5, 3), "points", (None, 3)).shape == (5, 3)  # tensors: via .shape
    check_shape(np.eye(3), "K", ("N", "N"))
    with pytest.raises(ValueError) as e:
        check_shape(np.zeros((3, 4)), "K", ("N", "N"))
    assert str(e.value) == "K must have shape (N, N), got (3, 4)"
    with pytest.raises(ValueError) as e:
        check_shape(np.zeros((4, 2)), "points", (None, 3))
    assert str(e.value) == "points must have shape (N, 3), got (4, 2)"
    with pytest.raises(ValueError) as e:
        check_shape(np.zeros(3), "prior", (6, None, 3))
    assert str(e.value) == "prior must have shape (6, N, 3), got (3,)"

    arr = check_array([[1, 2, 3]], "t", (1, 3))
    assert arr.dtype == np.float64 and arr.shape == (1, 3)
    pts = np.ones((10, 3))
    pts[[2, 7], 1] = [np.nan, np.inf]
    with pytest.raises(ValueError) as e:
        check_finite(pts, "source")
    assert str(e.value) == "source must be finite, got 2 NaN or inf value(s) in shape (10, 3)"
    assert check_array(pts, "source", (None, 3), finite=False).shape == (10, 3)
    with pytest.raises(ValueError) as e:
        check_array([["a", "b"]], "rgb")
    _one_line_error(e, "rgb must be an array of numbers")
    with pytest.raises(ValueError) as e:  # a huge array is described by its shape, not printed
        check_number(np.zeros((1000, 1000)), "scale")
    assert str(e.value) == "scale must be a finite number, got an array of shape (1000, 1000) (float64)"


def test_describe_interval():
    assert describe_interval(0, 1) == "in [0, 1]"
    assert describe_interval(0, 1, lo_open=True, hi_open=True) == "in (0, 1)"
    assert describe_interval(None, 5, hi_open=True) == "< 5"
    assert describe_interval(-math.inf, math.inf) == ""


# ----------------------------------------------------------------------------- config loading

@dataclass(frozen=True)
class _Sensor:
    baseline_m: float = bounded(0.075, lo=0.0, lo_open=True)
    subpixel: int = bounded(8, lo=1, integer=True)
    range_m: tuple[float, float] = bounded((0.2, 5.0), lo=0.0, pair=True)
    clip: float | None = bounded(None, lo=0.0, optional=True)
    name: str = "kinect"

    def __post_init__(self):
        check_bounds(self, "sensor.")


def test_bounded_fields_validate_and_convert():
    s = _Sensor(baseline_m=1, subpixel=np.int64(4), range_m=[0, 3])  # a frozen dataclass too
    assert s.baseline_m == 1.0 and isinstance(s.baseline_m, float)
    assert s.subpixel == 4 and type(s.subpixel) is int
    assert s.range_m == (0.0, 3.0) and s.clip is None
    assert set(field_bounds(_Sensor)) == {"baseline_m", "subpixel", "range_m", "clip"}
    assert field_bounds(_Sensor)["subpixel"] == Bounds(lo=1, integer=True)
    for kwargs, message in [
        ({"baseline_m": 0.0}, "sensor.baseline_m must be a number > 0.0, got 0.0"),
        ({"subpixel": 0}, "sensor.subpixel must be an integer >= 1, got 0"),
        ({"range_m": (3.0, 1.0)}, "sensor.range_m must have min <= max, got (3.0, 1.0)"),
        ({"clip": -1.0}, "sensor.clip must be a number >= 0.0 or null, got -1.0"),
        ({"baseline_m": "7.5e-2"}, "sensor.baseline_m must be a number > 0.0, got '7.5e-2' (a string: "
                                   "YAML reads 1e-3 without a dot as a string, write 1.0e-3)"),
    ]:
        with pytest.raises(ValueError) as e:
            _Sensor(**kwargs)
        assert str(e.value) == message
    with pytest.raises(ValueError, match="lo 2 > hi 1"):
        bounded(1, lo=2, hi=1)


def test_from_dict_unknown_key_and_bad_value_name_the_key():
    s = from_dict(_Sensor, {"range_m": [0.5, 2.0], "clip": 3}, "noise.yaml: sensor")
    assert s == _Sensor(range_m=(0.5, 2.0), clip=3.0)
    with pytest.raises(ValueError) as e:
        from_dict(_Sensor, {"baseline": 0.1}, "noise.yaml: sensor")
    assert str(e.value) == ("noise.yaml: sensor: unknown key(s) ['baseline']; known keys are "
                            "['baseline_m', 'clip', 'name', 'range_m', 'subpixel']")
    with pytest.raises(ValueError) as e:
        from_dict(_Sensor, {"subpixel": 0.5}, "noise.yaml: sensor")
    assert str(e.value) == "noise.yaml: sensor: sensor.subpixel must be an integer >= 1, got 0.5"
    with pytest.raises(ValueError) as e:
        check_keys(_Sensor, [("subpixel", 2)], "sensor")
    assert str(e.value) == "sensor: expected a mapping, got list"


def test_project_configs_use_the_shared_loading(tmp_path):
    from simdata.noise import DepthNoiseConfig
    from simdata.scene import SceneConfig
    from ssp_pose.config import Config, TrainConfig

    with pytest.raises(ValueError) as e:
        SceneConfig.from_dict({"p_upright": 2.0})
    _one_line_error(e, "p_upright", "[0.0, 1.0]", "2.0")
    with pytest.raises(ValueError) as e:
        DepthNoiseConfig.from_dict({"hole_fraction": 1.0})
    _one_line_error(e, "hole_fraction", "[0.0, 1.0)")
    with pytest.raises(ValueError) as e:
        Config.from_dict({"train": {"lr": -1e-3}})
    _one_line_error(e, "train.lr must be a number > 0.0, got -0.001")
    with pytest.raises(ValueError) as e:
        Config.from_dict({"model": {"n_point": 512}})
    _one_line_error(e, "config.model: unknown key(s) ['n_point']")
    path = tmp_path / "run.yaml"
    path.write_text("train:\n  lr: 1e-3\n")  # YAML 1.1: a string
    with pytest.raises(ValueError) as e:
        Config.from_yaml(path)
    _one_line_error(e, str(path), "train.lr", "write 1.0e-3")
    with pytest.raises(ValueError) as e:
        SceneConfig.from_dict({"lookat_jitter_m": "5e-2"})
    _one_line_error(e, "lookat_jitter_m", "write 1.0e-3")
    assert set(field_bounds(TrainConfig)) >= {"lr", "batch_size", "anneal_start", "seed", "num_workers"}
    cfg = Config.from_dict({"loss": {"lambda_pose": 4}, "train": {"grad_clip": None}})
    assert cfg.loss.lambda_pose == 4.0 and isinstance(cfg.loss.lambda_pose, float)
    assert cfg.train.grad_clip is None
    assert Config.from_dict(cfg.to_dict()) == cfg
    assert dataclasses.replace(cfg.train, seed=3).seed == 3


# ----------------------------------------------------------------------------- the house rule

PACKAGES = ("simdata", "ssp_pose", "grasp_env")
SCANNED = ("simdata", "ssp_pose", "grasp_env", "scripts", "bench")


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def cross_package_private_uses(path: Path, root: Path = ROOT) -> list[str]:
    """``file:line name`` for each ``_private`` module or name of another package that ``path``
    imports or reaches as an attribute of an imported module or name."""
    rel = path.relative_to(root)
    own = rel.parts[0] if rel.parts[0] in PACKAGES else None  # scripts/, bench/: no package
    tree = ast.parse(path.read_text(), str(path))
    found, foreign = [], set()  # names bound to another package's modules / objects
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            parts = node.module.split(".")
            if parts[0] not in PACKAGES or parts[0] == own:
                continue
            for alias in node.names:
                if any(map(_private, parts)) or _private(alias.name):
                    found.append(f"{rel}:{node.lineno} from {node.module} import {alias.name}")
                foreign.add(alias.asname or alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] not in PACKAGES or parts[0] == own:
                    continue
                if any(map(_private, parts)):
                    found.append(f"{rel}:{node.lineno} import {alias.name}")
                foreign.add(alias.asname or parts[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in foreign:
                found.append(f"{rel}:{node.lineno} {ast.unparse(node)}")
    return found


def test_the_scan_finds_private_uses(tmp_path):
    (tmp_path / "grasp_env").mkdir()
    bad = tmp_path / "grasp_env" / "bad.py"
    bad.write_text("from simdata._config import from_dict\n"
                   "from simdata.nocs_io import _encode_png, atomic_write_bytes\n"
                   "import simdata.shapes._geometry as geo\n"
                   "from simdata import nocs_io\n"
                   "from grasp_env.policies import _own_package_is_fine\n"
                   "x = nocs_io._imread('a', 0)\n"
                   "y = nocs_io.read_depth\n"
                   "z = self._private_attribute_of_self\n")
    assert cross_package_private_uses(bad, tmp_path) == [
        "grasp_env/bad.py:1 from simdata._config import from_dict",
        "grasp_env/bad.py:2 from simdata.nocs_io import _encode_png",
        "grasp_env/bad.py:3 import simdata.shapes._geometry",
        "grasp_env/bad.py:6 nocs_io._imread",
    ]


def test_no_module_uses_a_private_name_of_another_package():
    files = sorted(p for d in SCANNED for p in (ROOT / d).rglob("*.py"))
    assert len(files) > 40
    found = [hit for p in files for hit in cross_package_private_uses(p)]
    assert not found, "private names used across a package line:\n" + "\n".join(found)


# Where a name's value comes from, for the attribute scan below: this module (its own definitions,
# literals, ``self``), a third-party library, another project module, or a value of unknown origin
# (an unannotated parameter, a name bound elsewhere): the last two are another module's objects.
OWN, THIRD, FOREIGN, UNKNOWN = "own", "third-party", "foreign", "unknown"
_BUILTIN_NAMES = set(dir(builtins))
_SELF_NAMES = {"self", "cls"}


def _chain_root(node: ast.AST) -> ast.AST:
    """The base of an expression such as ``a.b(c)[0].d``: here the Name ``a``."""
    while isinstance(node, (ast.Attribute, ast.Subscript, ast.Call, ast.Starred, ast.Await)):
        node = node.func if isinstance(node, ast.Call) else node.value
    return node


def _bound_names(target: ast.AST):
    if isinstance(target, ast.Name):
        yield target.id
    elif isinstance(target, (ast.Tuple, ast.List)):
        for e in target.elts:
            yield from _bound_names(e)
    elif isinstance(target, ast.Starred):
        yield from _bound_names(target.value)


def _bindings(node: ast.AST):
    """(target, value) pairs a statement or expression node binds names with."""
    if isinstance(node, ast.Assign):
        return [(t, node.value) for t in node.targets]
    if isinstance(node, (ast.AnnAssign, ast.AugAssign, ast.NamedExpr)) and node.value is not None:
        return [(node.target, node.value)]
    if isinstance(node, (ast.For, ast.AsyncFor, ast.comprehension)):
        return [(node.target, node.iter)]
    if isinstance(node, ast.withitem) and node.optional_vars is not None:
        return [(node.optional_vars, node.context_expr)]
    return []


def private_attribute_reaches(path: Path, root: Path = ROOT) -> list[str]:
    """``file:line expr`` for each ``obj._name`` of ``path`` where ``obj`` is another project
    module's object: a name imported from another module of simdata / ssp_pose / grasp_env (the
    modules of the file's own package included: a ``_name`` is its module's), or a value derived
    from one (``model = SSPPose(cfg)``, ``env = make(...)``, ``u = env.unwrapped``, a parameter
    annotated with such a class), or a parameter of unknown origin (``def soak(env): env._x``).
    ``self._x`` and values of this module's own definitions, of literals and of third-party
    libraries are not reported. Each chain is reported at its first private link
    (``env.unwrapped._planner`` for ``env.unwrapped._planner._client``)."""
    rel = path.relative_to(root)
    module = ".".join(rel.with_suffix("").parts)
    module = module[:-len(".__init__")] if module.endswith(".__init__") else module
    tree = ast.parse(path.read_text(), str(path))
    origin: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            project = node.module.split(".")[0] in PACKAGES
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                own = node.module == module or full == module
                origin[alias.asname or alias.name] = (OWN if own else FOREIGN) if project else THIRD
        elif isinstance(node, ast.Import):
            for alias in node.names:
                project = alias.name.split(".")[0] in PACKAGES
                name = alias.asname or alias.name.split(".")[0]
                origin[name] = (OWN if alias.name == module else FOREIGN) if project else THIRD
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            origin[node.name] = OWN

    def origin_of(expr: ast.AST, names: dict[str, str]) -> str:
        base = _chain_root(expr)
        if isinstance(base, ast.Name):
            if base.id in _SELF_NAMES:
                return OWN
            if base.id in names:
                return names[base.id]
            return THIRD if base.id in _BUILTIN_NAMES else UNKNOWN
        return OWN  # a literal, a comprehension, an operator expression of this module

    found: list[str] = []

    def scan(body: list[ast.AST], names: dict[str, str], args: ast.arguments | None = None) -> None:
        names = dict(names)
        if args is not None:
            for a in args.posonlyargs + args.args + args.kwonlyargs + [args.vararg, args.kwarg]:
                if a is None or a.arg in _SELF_NAMES:
                    continue
                names[a.arg] = UNKNOWN if a.annotation is None else (
                    FOREIGN if origin_of(a.annotation, names) in (FOREIGN, UNKNOWN) else OWN)
        nodes, nested = [], []

        def collect(n: ast.AST) -> None:
            for c in ast.iter_child_nodes(n):
                if isinstance(c, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
                    nested.append(c)
                else:
                    nodes.append(c)
                    collect(c)

        for stmt in body:
            if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                nested.append(stmt)
            else:
                nodes.append(stmt)
                collect(stmt)
        changed = True
        while changed:  # a name bound from another project object is one, wherever it is bound
            changed = False
            for n in nodes:
                for target, value in _bindings(n):
                    o = origin_of(value, names)
                    for name in _bound_names(target):
                        rank = (OWN, THIRD, UNKNOWN, FOREIGN)
                        if name not in names or rank.index(o) > rank.index(names[name]):
                            if names.get(name) != o:
                                names[name], changed = o, True
        for n in nodes:
            if not (isinstance(n, ast.Attribute) and _private(n.attr)):
                continue
            inner, first = n.value, True
            while isinstance(inner, (ast.Attribute, ast.Subscript, ast.Call)):
                first &= not (isinstance(inner, ast.Attribute) and _private(inner.attr))
                inner = inner.func if isinstance(inner, ast.Call) else inner.value
            if first and isinstance(inner, ast.Name) and inner.id not in _SELF_NAMES \
                    and origin_of(inner, names) in (FOREIGN, UNKNOWN):
                found.append(f"{rel}:{n.lineno} {ast.unparse(n)}")
        for f in nested:
            if isinstance(f, ast.ClassDef):
                scan(f.body, names)
            elif isinstance(f, ast.Lambda):
                scan([f.body], names, f.args)
            else:
                scan(f.body, names, f.args)

    scan(tree.body, origin)
    return sorted(set(found), key=lambda hit: (int(hit.split(":")[1].split()[0]), hit))


def test_the_attribute_scan_finds_reaches_through_objects_of_other_modules(tmp_path):
    (tmp_path / "scripts").mkdir()
    bad = tmp_path / "scripts" / "bad.py"
    bad.write_text("import pyrender\n"
                   "from ssp_pose.model import SSPPose\n"
                   "from ssp_pose import infer\n"
                   "class Local:\n"
                   "    def __init__(self):\n"
                   "        self._mine = 1\n"
                   "        self._renderer = pyrender.OffscreenRenderer(8, 8)\n"
                   "    def draw(self):\n"
                   "        osr = self._renderer\n"
                   "        return osr._platform, self._mine\n"
                   "def features(model):\n"
                   "    return model._encode_obs(1)\n"
                   "def speed(cfg):\n"
                   "    net = SSPPose(cfg)\n"
                   "    pred = infer.Predictor.from_model(net, cfg)\n"
                   "    a = pred._prior[0]\n"
                   "    b = net.encoder._layers\n"
                   "    c = infer._private_helper\n"
                   "    mine = Local()\n"
                   "    return mine._mine, super()._load(), pyrender.x._y\n"
                   "def soak(env, policy):\n"
                   "    unwrapped = env.unwrapped\n"
                   "    return unwrapped._planner._client, policy.planner._client\n")
    assert private_attribute_reaches(bad, tmp_path) == [
        "scripts/bad.py:12 model._encode_obs",
        "scripts/bad.py:16 pred._prior",
        "scripts/bad.py:17 net.encoder._layers",
        "scripts/bad.py:18 infer._private_helper",
        "scripts/bad.py:23 policy.planner._client",
        "scripts/bad.py:23 unwrapped._planner",
    ]


#: Reaches that their owners remove in work of their own (none left).
KNOWN_REACHES: tuple[str, ...] = ()


def test_no_module_reaches_a_private_attribute_of_another_modules_object():
    files = sorted(p for d in SCANNED for p in (ROOT / d).rglob("*.py"))
    hits = [hit for p in files for hit in private_attribute_reaches(p)]
    found = [hit for hit in hits if not hit.startswith(KNOWN_REACHES)]
    assert not found, "private attributes of other modules' objects:\n" + "\n".join(found)
    stale = [known for known in KNOWN_REACHES if not any(hit.startswith(known) for hit in hits)]
    assert not stale, f"no reach left in {stale}: remove them from KNOWN_REACHES"


def test_utils_import_no_heavy_dependency_and_no_other_project_module():
    import subprocess
    import sys

    code = ("import importlib, pkgutil, sys, simdata.utils as u\n"
            "for m in pkgutil.iter_modules(u.__path__): importlib.import_module('simdata.utils.' + m.name)\n"
            "print(' '.join(sorted(sys.modules)))")
    loaded = set(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                                cwd=ROOT).stdout.split())
    assert {"simdata.utils.atomic", "simdata.utils.checks", "simdata.utils.config"} <= loaded
    assert not loaded & {"cv2", "torch", "pybullet", "trimesh", "scipy", "yaml", "pyrender"}
    assert {m for m in loaded if m.split(".")[0] in PACKAGES} - {"simdata", "simdata.utils"} \
        == {m for m in loaded if m.startswith("simdata.utils.")}


def _outside(bounds: Bounds) -> list:
    """Values just outside each finite side of ``bounds`` (the bound itself on an open side)."""
    out = []
    step = 1 if bounds.integer else 1e-3
    if bounds.lo is not None:
        lo = bounds.lo if bounds.lo_open else bounds.lo - step
        out.append((lo, bounds.hi if bounds.hi is not None else lo + 1) if bounds.pair else lo)
    if bounds.hi is not None:
        hi = bounds.hi if bounds.hi_open else bounds.hi + step
        out.append((bounds.lo if bounds.lo is not None else hi - 1, hi) if bounds.pair else hi)
    out.append("0.5" if not bounds.pair else (0.5, "1"))  # never a number given as text
    return out


def test_every_declared_bound_of_the_project_configs_is_enforced():
    from simdata.noise import DepthNoiseConfig
    from ssp_pose.data.masks import MaskPerturbConfig
    from simdata.scene import SceneConfig
    from ssp_pose.config import LossConfig, ModelConfig, TrainConfig

    checked = 0
    for cls, prefix in ((SceneConfig, ""), (DepthNoiseConfig, ""), (MaskPerturbConfig, ""),
                        (ModelConfig, "model."), (LossConfig, "loss."), (TrainConfig, "train.")):
        declared = field_bounds(cls)
        assert declared, cls
        cls()  # the defaults lie within their bounds
        for name, bounds in declared.items():
            for value in _outside(bounds):
                with pytest.raises(ValueError) as e:
                    cls(**{name: value})
                _one_line_error(e, f"{prefix}{name}")
                checked += 1
    assert checked > 100


def _imported_packages(path: Path) -> set[str]:
    """Top-level project packages that ``path`` imports (anywhere in the file, lazily too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
    return found & set(PACKAGES)


def test_data_flows_one_way_simdata_ssp_pose_grasp_env():
    upstream = {"simdata": {"simdata"}, "ssp_pose": {"simdata", "ssp_pose"},
                "grasp_env": {"simdata", "ssp_pose", "grasp_env"}}
    wrong = [f"{p.relative_to(ROOT)} imports {sorted(_imported_packages(p) - allowed)}"
             for package, allowed in upstream.items() for p in sorted((ROOT / package).rglob("*.py"))
             if _imported_packages(p) - allowed]
    assert not wrong, "imports against the flow simdata -> ssp_pose -> grasp_env:\n" + "\n".join(wrong)
    utils = [p for p in (ROOT / "simdata" / "utils").rglob("*.py")
             if any(node.module.startswith("simdata.") and not node.module.startswith("simdata.utils")
                    for node in ast.walk(ast.parse(p.read_text())) if isinstance(node, ast.ImportFrom)
                    and node.module)]
    assert not utils, f"simdata.utils must not import the rest of the project: {utils}"


CONTRACT = {"simdata.categories", "simdata.camera", "simdata.nocs_io", "simdata.prior",
            "simdata.utils"}


def test_ssp_pose_reads_only_the_contract_of_simdata():
    """The learner reads the generator's output through the NOCS contract (categories, camera,
    formats, priors, utilities), never through the generator itself."""
    wrong = []
    for p in sorted((ROOT / "ssp_pose").rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = ([f"simdata.{a.name}" for a in node.names] if node.module == "simdata"
                         else [node.module])
            else:
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                if name.split(".")[0] == "simdata" and not any(
                        name == c or name.startswith(c + ".") for c in CONTRACT):
                    wrong.append(f"{p.relative_to(ROOT)}:{node.lineno} {name}")
    assert not wrong, "ssp_pose imports simdata beyond the contract:\n" + "\n".join(wrong)


def test_one_line_cli_errors(capsys):
    """The scripts' shared CLI conventions: a usage mistake is one line and exit status 2; a
    caught error is one line even when its message spans several."""
    from simdata.utils.cli import OneLineParser, fail

    ap = OneLineParser(prog="tool", error_prefix="tool: ")
    ap.add_argument("--n", type=int, required=True)
    with pytest.raises(SystemExit) as exc:
        ap.parse_args(["--n", "x"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err == "tool: error: argument --n: invalid int value: 'x' (see --help)\n"
    assert fail(ValueError("my  data/x.yaml: line 3:\n  bad value")) == 2
    assert capsys.readouterr().err == "error: my  data/x.yaml: line 3: bad value\n"  # the path's spaces kept
