"""Scene-generation pipeline: sample -> settle -> render -> noise -> encode -> write, per scene.

Stages (each replaceable): :func:`simdata.scene.sample_scene` (pybullet), the renderer
(:class:`simdata.render.Renderer`), :func:`simdata.noise.add_depth_noise`, and the NOCS writer
(:mod:`simdata.nocs_io`). A scene is the unit of work: it is a pure function of
``(seed, split, scene_index, config)``, so any number of local processes or Ray workers produce
identical files, and ``--resume`` simply redoes the scenes that are not complete.

Output layout of a root ``DIR`` (the SPD-prepared CAMERA25 layout)::

    DIR/meta.json                                    config, seed, code version, intrinsics, counts
    DIR/CAMERA/{split}/{scene:05d}/{frame:04d}_{color,depth,depth_clean,mask,coord}.png, _meta.txt, _label.pkl
    DIR/CAMERA/{split}_list.txt                      lines "{split}/{scene:05d}/{frame:04d}"
    DIR/obj_models/{split}/{synset}/{model_id}/model.obj, bbox.txt, model.mtl, texture.png
    DIR/obj_models/camera_{split}.pkl                model id -> (1024, 3) points (NOCS scale)
    DIR/obj_models/mug_meta.pkl                      mug model id -> [T0, s0]
    DIR/preview.png                                  scripts/generate_scenes.py --preview N (simdata.preview)

Workers: ``run(workers=N)`` starts N ``spawn`` processes, each capped at its share of the cores
(:mod:`simdata.threads`: llvmpipe, OpenMP / BLAS and OpenCV pools), so N workers on N cores do
not fight for them. Within a worker, the noise, encoding and writing of a frame run in one thread
while the next frame renders.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import shutil
import subprocess
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simdata import categories, nocs_io, shapes
from simdata.utils.atomic import TMP_SUFFIX, atomic_write_bytes, atomic_write_json
from simdata.utils.checks import check_fits_memory, check_workers
from simdata.utils.cli import first_line
from simdata.utils.lock import exclusive_lock
from simdata.noise import DepthNoiseConfig, add_depth_noise
from simdata.scene import SceneConfig, mesh_pool, sample_camera_poses, sample_scene

DISTRACTOR_SYNSET = "00000000"
MAX_FRAMES_PER_SCENE = nocs_io.FRAMES_PER_SCENE
# SPD's list builder drops frames with a box wider than 600 px or taller than 440 px (at 640x480).
MAX_BOX_FRACTION = (440 / 480, 600 / 640)
CAMERA_RETRIES = 8


@dataclass
class GenerateConfig:
    """Scene sampling and sensor-noise settings of a generation run (``--config FILE`` YAML:
    top-level keys ``scene`` and ``noise`` mapped onto :class:`SceneConfig` and
    :class:`DepthNoiseConfig`; ``meshes`` and ``mix`` may also stand at the top level, as on the
    command line, and then go to ``scene``)."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "GenerateConfig":
        if d is not None and not isinstance(d, dict):
            raise ValueError(f"config: expected a mapping, got {type(d).__name__}")
        d = dict(d or {})
        unknown = set(d) - {"scene", "noise", "meshes", "mix"}
        if unknown:
            raise ValueError(f"config: unknown top-level keys {sorted(unknown)}; expected 'scene', 'noise' "
                             "(and 'meshes', 'mix')")
        scene = d.get("scene") or {}
        if not isinstance(scene, dict):
            raise ValueError(f"config: 'scene' must be a mapping, got {type(scene).__name__}")
        scene = dict(scene)
        for key in ("meshes", "mix"):
            if key in d:
                if key in scene:
                    raise ValueError(f"config: {key!r} given both at the top level and under 'scene'")
                scene[key] = d[key]
        return cls(SceneConfig.from_dict(scene), DepthNoiseConfig.from_dict(d.get("noise") or {}))

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "GenerateConfig":
        import yaml

        try:
            with open(path) as f:
                data = yaml.safe_load(f)
        except OSError as e:
            raise ValueError(f"config file {path}: {e.strerror}") from e
        except yaml.YAMLError as e:
            raise ValueError(f"config file {path} is not valid YAML: {e}") from e
        if data is not None and not isinstance(data, dict):
            raise ValueError(f"config file {path} must hold a mapping")
        try:
            return cls.from_dict(data)
        except ValueError as e:
            raise ValueError(f"config file {path}: {e}") from e

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene.to_dict(), "noise": dataclasses.asdict(self.noise)}


def scene_dir(root: Path, split: str, scene_index: int) -> Path:
    return Path(root) / "CAMERA" / split / f"{scene_index:05d}"


def scene_complete(root: Path, split: str, scene_index: int, frames: int) -> bool:
    d = scene_dir(root, split, scene_index)
    return all(nocs_io.frame_complete(d, f) for f in range(frames))


def _synset(shape: shapes.ShapeInstance) -> str:
    return categories.get(shape.class_id).synset if shape.class_id else DISTRACTOR_SYNSET


def _boxes_fit(labelled, frame) -> bool:
    h, w = frame.depth_m.shape
    for inst_id in labelled:
        y1, x1, y2, x2 = frame.info(inst_id).bbox
        if (y2 - y1) > MAX_BOX_FRACTION[0] * h or (x2 - x1) > MAX_BOX_FRACTION[1] * w:
            return False
    return True


def _frame_record(scene, frame, depth_noisy_m: np.ndarray, split: str) -> nocs_io.FrameRecord | None:
    """Encode one rendered frame; None when no object instance is labelled (SPD would skip it)."""
    instance = frame.instance
    mask = np.full(instance.shape, nocs_io.BACKGROUND, dtype=np.uint8)
    mask[instance > 0] = instance[instance > 0]
    depth_clean_mm = np.round(frame.depth_m * 1000.0).clip(0, 65535).astype(np.uint16)
    depth_mm = np.round(depth_noisy_m * 1000.0).clip(0, 65535).astype(np.uint16)
    meta, rows = [], []
    labelled = set(nocs_io.visible_instances(mask, depth_mm))
    for obj in scene.objects:
        shape = obj.shape
        meta.append(nocs_io.MetaLine(obj.instance_id, shape.class_id, _synset(shape), shape.instance_id))
        info = frame.info(obj.instance_id)
        if shape.class_id == 0 or obj.instance_id not in labelled:
            continue
        rows.append({
            "instance_id": obj.instance_id, "class_id": shape.class_id, "model_id": shape.instance_id,
            "R": info.R, "t": info.t, "scale": info.scale, "nocs_size": shape.nocs_size,
            "handle_visible": info.handle_visible, "bbox": nocs_io.mask_bbox(mask, obj.instance_id),
        })
    if not rows or not _boxes_fit([r["instance_id"] for r in rows], frame):
        return None
    mug_meta = {
        o.shape.instance_id: [o.shape.body_shift, o.shape.body_scale]
        for o in scene.objects if o.shape.body_shift is not None
    }
    label = nocs_io.build_label(rows, split_is_test=split != "train", mug_meta=mug_meta)
    return nocs_io.FrameRecord(
        color=frame.color, depth_mm=depth_mm, depth_clean_mm=depth_clean_mm, mask=mask,
        nocs=frame.nocs, nocs_valid=instance > 0, meta=meta, label=label,
    )


_RENDERERS: dict[tuple, Any] = {}


def _renderer(config: SceneConfig):
    """One renderer (OSMesa context) per process and image size, reused across scenes."""
    from simdata.render import Renderer

    key = (config.image_width, config.image_height, tuple(config.intrinsics))
    if key not in _RENDERERS:
        _RENDERERS[key] = Renderer(config.image_width, config.image_height, config.K)
    return _RENDERERS[key]


def generate_scene(
    root: str | os.PathLike, split: str, scene_index: int, seed: int, frames: int,
    config: GenerateConfig | None = None, shape_cache: dict | None = None,
) -> dict[str, Any]:
    """Generate and write scene ``scene_index``; frames already complete are kept as they are.

    Deterministic: the scene and its camera poses come from ``rng([seed, scene_index])`` and each
    frame's noise from ``rng([seed, scene_index, frame, attempt])``, so a resumed run writes the
    same bytes. Returns the timing breakdown (s), counts and ``models``: the model-pickle entries of
    its labelled shapes (:func:`model_entry`, by model id) for :func:`finalize`.
    """
    config = config or GenerateConfig()
    if not 1 <= frames <= MAX_FRAMES_PER_SCENE:
        raise ValueError(f"frames per scene must be in 1..{MAX_FRAMES_PER_SCENE}, got {frames}")
    root = Path(root)
    out = scene_dir(root, split, scene_index)
    out.mkdir(parents=True, exist_ok=True)
    nocs_io.remove_partial_frames(out)
    timing = {"physics": 0.0, "render": 0.0, "noise": 0.0, "write": 0.0}
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, scene_index])
    scene = sample_scene(rng, split, config.scene, shape_cache=shape_cache)
    timing["physics"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    for obj in scene.objects:  # models first: a complete frame always has its models
        if not nocs_io.model_written(root, split, _synset(obj.shape), obj.shape.instance_id):
            nocs_io.write_model(root, split, _synset(obj.shape), obj.shape.instance_id, obj.shape.mesh,
                                obj.shape.texture)
    timing["write"] += time.perf_counter() - t0
    renderer = _renderer(config.scene)

    def render(f: int, attempt: int):
        frng = np.random.default_rng([seed, scene_index, f, attempt])
        cam = sample_camera_poses(frng, scene, 1, config.scene)[0]
        t0 = time.perf_counter()
        frame = renderer.render(scene, cam)
        timing["render"] += time.perf_counter() - t0
        return frame, frng

    def finish(f: int, frame, frng) -> bool:
        """Noise, encode and write frame ``f``; False if no object is labelled (try another view)."""
        t0 = time.perf_counter()
        noisy = add_depth_noise(frame.depth_m, frame.K, frng, config.noise)
        t1 = time.perf_counter()
        record = _frame_record(scene, frame, noisy, split)
        if record is not None:
            nocs_io.write_frame(out, f, record)
        timing["noise"] += t1 - t0
        timing["write"] += time.perf_counter() - t1
        return record is not None

    # Noise and encoding of a frame run in a thread while the next frame renders (numpy, OpenCV
    # and the GL calls release the GIL); each frame's random stream is its own, so the bytes do
    # not depend on the overlap. A frame that sees no labelled object is redone with the next
    # attempt's camera once the first attempts are through.
    todo = [f for f in range(frames) if not nocs_io.frame_complete(out, f)]
    retry = []
    with ThreadPoolExecutor(max_workers=1) as worker:
        in_flight: deque = deque()
        for f in todo:
            frame, frng = render(f, 0)
            in_flight.append((f, worker.submit(finish, f, frame, frng)))
            while len(in_flight) > 1 or (f == todo[-1] and in_flight):  # at most one frame waits
                g, job = in_flight.popleft()
                if not job.result():
                    retry.append(g)
    for f in retry:
        if not any(finish(f, *render(f, attempt)) for attempt in range(1, CAMERA_RETRIES)):
            raise RuntimeError(f"scene {scene_index}: no camera pose in {CAMERA_RETRIES} tries sees a labelled object")
    written = len(todo)
    # The model pickles' entries of this scene's shapes, from the shapes already built here, so
    # that finalize need not rebuild them in one process.
    models = {obj.shape.instance_id: model_entry(obj.shape) for obj in scene.objects if obj.shape.class_id}
    return {"scene": scene_index, "frames_written": written, "objects": len(scene.objects), "models": models,
            **timing}


def model_entry(shape: shapes.ShapeInstance) -> tuple[np.ndarray, list | None]:
    """``shape``'s entries in the model pickles: 1024 surface points in its NOCS frame (float32,
    seeded by the shape) for ``camera_{split}.pkl`` and, for a mug, [T0, s0] for ``mug_meta.pkl``
    (None otherwise)."""
    from simdata.prior import instance_points

    points = instance_points(shape, 1024, seed=shape.seed).astype(np.float32)
    return points, None if shape.body_shift is None else [shape.body_shift, shape.body_scale]


# ----------------------------------------------------------------------------- a whole run


def code_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("ssp-sim2grasp")
    except PackageNotFoundError:
        v = "unknown"
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
            text=True, timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        rev = ""
    return f"{v}+{rev}" if rev else v


@contextlib.contextmanager
def root_lock(root: Path):
    """Hold an exclusive lock on the dataset root while its shared files (``meta.json``,
    ``obj_models/mug_meta.pkl``) are read, merged and written: two runs writing other splits
    into one root at once (a train and a test generation side by side) keep each other's records.
    The lock is the root folder's own (``flock`` on its descriptor): no lock file in the dataset."""
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _first_difference(old: Any, new: Any, path: str = "") -> str | None:
    """The first key path (``scene.image_width``) where two JSON values differ; None if equal."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            if k not in old or k not in new:
                return f"{path}{k}"
            d = _first_difference(old[k], new[k], f"{path}{k}.")
            if d is not None:
                return d
        return None
    return None if old == new else path.rstrip(".") or "(value)"


def check_run_matches(root: Path, split: str, run: dict[str, Any], resume: bool) -> None:
    """Refuse a run that would mix with what ``root/meta.json`` records: ``--resume`` of ``split``
    with another seed, frame count or config than the run it completes (``num_scenes`` may grow),
    and any split rendered with another camera (image size, intrinsics) than the root's other
    splits (one root holds one camera: :class:`ssp_pose.data.dataset.PoseDataset` reads it once)."""
    path = root / "meta.json"
    if not path.exists():
        return
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is unreadable ({e}): repair or remove it, or choose another --out") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("splits", {}), dict) \
            or not all(isinstance(v, dict) for v in meta.get("splits", {}).values()):
        raise ValueError(f"{path}: not a meta.json of this generator (expected an object with a 'splits' object "
                         f"of run records, got a JSON {type(meta).__name__}): choose another --out")
    new = json.loads(json.dumps(run))  # tuples -> lists, as stored
    old = meta.get("splits", {}).get(split)
    if resume and old is not None:
        for key in ("seed", "frames_per_scene"):
            if old.get(key) != new[key]:
                raise ValueError(
                    f"--resume: {path} records the {split} run with {key} {old.get(key)!r}, this run has "
                    f"{new[key]!r}: resume with the arguments of that run, or choose another --out")
        diff = _first_difference(old.get("config"), new["config"])
        if diff is not None:
            raise ValueError(
                f"--resume: {path} records the {split} run with another config (first difference: {diff}): "
                f"resume with the --config / --meshes / --mix of that run, or choose another --out")
    scene = new["config"]["scene"]
    camera = {"image_size": [scene["image_width"], scene["image_height"]], "intrinsics": scene["intrinsics"]}
    for other, rec in sorted(meta.get("splits", {}).items()):
        if other == split:
            continue
        o = (rec.get("config") or {}).get("scene") or {}
        if not {"image_width", "image_height", "intrinsics"} <= set(o):
            continue  # a record without its camera (not written by this generator): nothing to compare
        theirs = {"image_size": [o["image_width"], o["image_height"]], "intrinsics": o["intrinsics"]}
        for key in ("image_size", "intrinsics"):
            if theirs[key] != camera[key]:
                raise ValueError(
                    f"{path}: the {other} split was rendered with {key} {theirs[key]}, this {split} run asks "
                    f"for {camera[key]}; one dataset root holds one camera: choose another --out")


def check_output_dir(root: Path, split: str, resume: bool) -> None:
    """Refuse an unwritable folder, or one that already has frames of ``split`` unless resuming."""
    if root.exists() and not root.is_dir():
        raise ValueError(f"--out {root}: exists and is not a folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {root}: cannot create the folder: {e.strerror}") from e
    probe = root / f".write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"--out {root}: the folder is not writable: {e.strerror}") from e
    split_dir = root / "CAMERA" / split
    # a file, not an empty scene folder a run refused mid-way left behind
    if not resume and split_dir.exists() and any(f.is_file() for f in split_dir.rglob("*")):
        raise ValueError(f"{split_dir} already holds scenes: pass --resume to complete the run, or choose another --out")
    meta_path = root / "meta.json"
    if resume and meta_path.exists():
        try:
            json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{meta_path} is unreadable ({e}); cannot resume") from e


def write_dataset_meta(root: Path, split: str, run: dict[str, Any]) -> None:
    """Merge this split's run description into ``meta.json`` (atomic)."""
    path = root / "meta.json"
    with root_lock(root):
        meta = json.loads(path.read_text()) if path.exists() else {}
        meta.setdefault("format", nocs_io.SIMDATA_FORMAT)
        meta["code_version"] = code_version()
        meta.setdefault("splits", {})[split] = run
        cfg = run["config"]["scene"]
        fx, fy, cx, cy = cfg["intrinsics"]
        meta["intrinsics"] = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
        meta["image_size"] = [cfg["image_width"], cfg["image_height"]]
        atomic_write_json(path, meta, indent=1, sort_keys=True)


def finalize(root: Path, split: str, num_scenes: int, frames: int,
             config: GenerateConfig | None = None, models: dict | None = None) -> dict[str, int]:
    """Write the model-point pickle, mug_meta and, last, the list file from the complete frames of
    ``split`` (``config`` names the meshes folder whose models the frames may hold).

    ``models``: model id -> :func:`model_entry`, as the scene workers returned them. A model they
    did not return (a scene done by an earlier run) is taken from the pickles an earlier
    ``finalize`` of this root wrote, else rebuilt from its id: each is a function of the id, so
    the files come out the same whichever way.
    """
    entries, classes = [], {}
    for s in range(num_scenes):
        d = scene_dir(root, split, s)
        for f in range(frames):
            if not nocs_io.frame_complete(d, f):
                raise RuntimeError(f"frame {d}/{f:04d} is incomplete: run again with --resume")
            entries.append(nocs_io.frame_entry(split, s, f))
            classes.update((m.model_id, m.class_id) for m in nocs_io.read_meta(d / f"{f:04d}_meta.txt") if m.class_id)
    found = {k: v for k, v in (models or {}).items() if k in classes}
    found.update(_earlier_entries(root, split, {k: c for k, c in classes.items() if k not in found}))
    missing = sorted(set(classes) - set(found))
    if missing:
        known = {s.instance_id: s for s in _SHAPE_CACHE.values()}  # this process's shapes (one worker)
        for items in (mesh_pool(config.scene, split) or {}).values() if config else ():
            known.update((s.instance_id, s) for s in items)
        for model_id in missing:
            found[model_id] = model_entry(known.get(model_id) or shapes.from_instance_id(model_id))
    points = {k: found[k][0] for k in sorted(found)}
    mug_meta = {k: found[k][1] for k in sorted(found) if found[k][1] is not None}
    nocs_io.write_model_points(root / "obj_models" / f"camera_{split}.pkl", points)
    if mug_meta:
        with root_lock(root):  # shared by the splits: merged
            nocs_io.write_mug_meta(root / "obj_models" / "mug_meta.pkl", mug_meta)
    # The list last: a reader of a set still being extended (--resume) never sees a frame whose
    # models the pickle does not hold yet.
    nocs_io.write_list(root / "CAMERA" / f"{split}_list.txt", entries)
    return {"frames": len(entries), "models": len(points)}


def _earlier_entries(root: Path, split: str, classes: dict[str, int]) -> dict[str, tuple]:
    """The entries of the models ``classes`` names (id -> class id) held by the pickles an earlier
    ``finalize`` of ``root`` wrote; a mug only with its mug_meta entry. Empty where there are
    none or they do not read (then the models are rebuilt)."""
    path, meta_path = root / "obj_models" / f"camera_{split}.pkl", root / "obj_models" / "mug_meta.pkl"
    if not classes or not path.is_file():
        return {}
    try:
        points = nocs_io.read_model_points(path)
        mug_meta = nocs_io.read_mug_meta(meta_path) if meta_path.is_file() else {}
    except ValueError:
        return {}
    mug = categories.get("mug").class_id
    out = {}
    for model_id, class_id in classes.items():
        if model_id in points and (class_id != mug or model_id in mug_meta):
            entry = mug_meta.get(model_id) if class_id == mug else None
            out[model_id] = (np.asarray(points[model_id], dtype=np.float32), entry)
    return out


def _worker_task(args) -> dict[str, Any]:
    root, split, index, seed, frames, config_dict = args
    return generate_scene(root, split, index, seed, frames, GenerateConfig.from_dict(config_dict), _SHAPE_CACHE)


_SHAPE_CACHE: dict = {}


def run(
    out: str | os.PathLike, num_scenes: int, frames_per_scene: int, seed: int, split: str,
    workers: int = 1, resume: bool = False, ray_address: str | None = None,
    config: GenerateConfig | None = None, progress: bool = True,
) -> dict[str, Any]:
    """Generate ``num_scenes`` scenes of ``frames_per_scene`` frames into ``out`` (see module doc)."""
    if split not in shapes.SPLITS:
        raise ValueError(f"unknown split {split!r}: expected one of {list(shapes.SPLITS)}")
    if num_scenes < 1:
        raise ValueError(f"--num-scenes must be at least 1, got {num_scenes}")
    if not 1 <= frames_per_scene <= MAX_FRAMES_PER_SCENE:
        raise ValueError(f"--frames-per-scene must be in 1..{MAX_FRAMES_PER_SCENE} (the public loaders' limit), got {frames_per_scene}")
    check_workers(workers, "--workers")
    if seed < 0:
        raise ValueError(f"--seed must be non-negative, got {seed}")
    config = config or GenerateConfig()
    mesh_pool(config.scene, split)  # a bad meshes folder fails here, before anything is written
    if not str(out).strip():
        raise ValueError("--out: an empty path (name the dataset root folder)")
    # The run's bookkeeping (a task and a record per scene, the finished frames' list) before any of it.
    check_fits_memory(num_scenes * (len(json.dumps(config.to_dict())) + 512.0)
                      + num_scenes * frames_per_scene * 256.0, f"--num-scenes {num_scenes}")
    root = Path(out)
    with _ray_connection(ray_address):
        return _run(root, num_scenes, frames_per_scene, seed, split, workers, resume, ray_address, config, progress)


def _run(root: Path, num_scenes: int, frames_per_scene: int, seed: int, split: str, workers: int, resume: bool,
         ray_address: str | None, config: GenerateConfig, progress: bool) -> dict[str, Any]:
    missing = [p for p in [root, *root.parents] if not p.exists()]
    check_output_dir(root, split, resume)  # bad folders refused before the lock is taken
    run_info = {"seed": seed, "num_scenes": num_scenes, "frames_per_scene": frames_per_scene,
                "config": config.to_dict(), "status": "running"}
    undo = _Undo(root, split, missing[-1] if missing else None)
    split_dir = root / "CAMERA" / split
    split_dir.mkdir(parents=True, exist_ok=True)
    # One writer per split for the whole run, on the split's folder (no lock file in the dataset).
    with exclusive_lock(split_dir, f"--out {root} --split {split}"):
        try:  # again under the lock: a writer that finished meanwhile left scenes this run must not mix with
            check_output_dir(root, split, resume)
            check_run_matches(root, split, run_info, resume)
        except ValueError:
            undo.refused()
            raise
        if resume:
            _remove_stray_temporaries(root, split)
        try:
            write_dataset_meta(root, split, run_info)
            todo = [i for i in range(num_scenes) if not (resume and scene_complete(root, split, i, frames_per_scene))]
            tasks = [(str(root), split, i, seed, frames_per_scene, config.to_dict()) for i in todo]
            start = time.perf_counter()
            stats = list(_execute(tasks, workers, ray_address, progress))
            wall = time.perf_counter() - start
            models = {k: v for st in stats for k, v in st.pop("models").items()}
            counts = finalize(root, split, num_scenes, frames_per_scene, config, models)
        except Exception as e:
            undo(run_info, resume, e)
            raise
        written = sum(s["frames_written"] for s in stats)
        breakdown = {k: sum(s[k] for s in stats) for k in ("physics", "render", "noise", "write")}
        run_info.update(status="complete", **counts)
        write_dataset_meta(root, split, run_info)
    return {"frames_written": written, "scenes_done": len(stats), "wall_s": wall,
            "fps": written / wall if wall > 0 else 0.0, "breakdown_s": breakdown, **counts}


def worker_pool(workers: int):
    """A ``spawn`` pool of ``workers`` processes, each capped at its share of the cores
    (:func:`simdata.threads.worker_share`: llvmpipe, OpenMP / BLAS and OpenCV threads), so that
    ``workers`` processes on as many cores do not fight over them."""
    import multiprocessing as mp

    from simdata.threads import worker_environment, worker_share

    share = worker_share(workers)
    # 'spawn': a fresh interpreter per worker, so no OSMesa/pybullet state is forked; the caps
    # are in its environment before it imports anything.
    with worker_environment(share):
        return mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(share,))


def _init_worker(threads: int) -> None:
    from simdata.threads import apply_caps

    apply_caps(threads)


def _remove_stray_temporaries(root: Path, split: str) -> None:
    """The atomic writers' temporaries of the root's own files that a killed run left
    (``.meta.json.{random}.tmp`` ...; a frame's are its scene's business: ``nocs_io``). The shared
    files are written under :func:`root_lock`, so holding it no other split's write is in flight."""
    with root_lock(root):
        for folder, name in ((root, "meta.json"), (root / "CAMERA", f"{split}_list.txt"),
                             (root / "obj_models", f"camera_{split}.pkl"), (root / "obj_models", "mug_meta.pkl")):
            for tmp in folder.glob(f".{name}.*{TMP_SUFFIX}") if folder.is_dir() else []:
                tmp.unlink(missing_ok=True)


class _Undo:
    """What a failed run does to the root it found (the state is read when the run starts).

    A fresh split's run that fails (a corrupt background image, a mesh of the wrong unit, an
    unreachable Ray address) takes back everything it wrote: its scene folder, list file and model
    pickle, ``meta.json`` as it was (or none), and the root itself when the run made it. A
    ``--resume`` keeps its complete frames for the next resume and records ``status: failed``
    with the reason in the split's ``meta.json`` record. An interrupted run (Ctrl-C, SIGKILL)
    stays ``running``: ``--resume`` completes it.
    """

    def __init__(self, root: Path, split: str, created: Path | None):
        self.root, self.split, self.created = root, split, created
        self.meta = (root / "meta.json").read_bytes() if (root / "meta.json").is_file() else None
        self.mine = [root / "CAMERA" / split, root / "CAMERA" / f"{split}_list.txt",
                     root / "obj_models" / f"camera_{split}.pkl", root / "obj_models" / "mug_meta.pkl",
                     root / "obj_models" / split, root / "CAMERA", root / "obj_models"]
        self.mine = [p for p in self.mine if not p.exists()]  # what this run will have made

    def refused(self) -> None:
        """A run refused before it wrote anything: the (empty) folders it made go again."""
        self._remove_empty_folders()

    def __call__(self, run_info: dict, resume: bool, error: BaseException) -> None:
        if resume:
            write_dataset_meta(self.root, self.split, {**run_info, "status": "failed",
                                                       "error": f"{type(error).__name__}: {first_line(error)}"})
            return
        root, split = self.root, self.split
        with root_lock(root):  # the shared files: another split's writer may be at work beside this one
            path = root / "meta.json"
            try:
                meta = json.loads(path.read_text()) if path.is_file() else {}
            except (OSError, ValueError):
                meta = {}
            others = sorted(k for k in (meta.get("splits") or {}) if k != split) if isinstance(meta, dict) else []
            # this split's own files (a fresh run's split folder held no file when it started)
            for own in (root / "CAMERA" / split, root / "obj_models" / split):
                shutil.rmtree(own, ignore_errors=True)
            for own in (root / "CAMERA" / f"{split}_list.txt", root / "obj_models" / f"camera_{split}.pkl"):
                if own in self.mine:
                    own.unlink(missing_ok=True)
            mug_meta = root / "obj_models" / "mug_meta.pkl"
            if mug_meta in self.mine and not others:
                mug_meta.unlink(missing_ok=True)
            if others:  # keep the other splits' records; drop this one's
                meta["splits"].pop(split, None)
                atomic_write_json(path, meta, indent=1, sort_keys=True)
            elif self.meta is None:
                path.unlink(missing_ok=True)
            else:
                atomic_write_bytes(path, self.meta)
        if root / "CAMERA" / split not in self.mine:
            (root / "CAMERA" / split).mkdir(parents=True, exist_ok=True)  # the empty folder it found
        self._remove_empty_folders()

    def _remove_empty_folders(self) -> None:
        """The folders this run made, where they are empty again (the root and its parents too)."""
        folders = [p for p in self.mine if p.suffix == ""]  # CAMERA/<split>, obj_models/<split>, CAMERA, obj_models
        if self.created is not None:
            folders += [self.root, *[p for p in self.root.parents if p == self.created or self.created in p.parents]]
        for folder in folders:
            try:
                folder.rmdir()
            except OSError:  # not empty (another writer's files), or gone already
                pass


def _execute(tasks, workers: int, ray_address: str | None, progress: bool):
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), unit="scene", disable=not progress, desc="scenes")
    try:
        if ray_address:
            yield from _execute_ray(tasks, ray_address, bar)
        elif workers == 1:
            from simdata.threads import apply_caps, worker_share

            apply_caps(worker_share(1))
            for task in tasks:
                yield _worker_task(task)
                bar.update()
        else:
            with worker_pool(workers) as pool:
                for result in pool.imap_unordered(_worker_task, tasks):
                    yield result
                    bar.update()
    finally:
        bar.close()


@contextlib.contextmanager
def _ray_connection(address: str | None):
    """Ray started or joined for the run (``--ray local`` / ``HOST:PORT``), before anything is
    written: an address it cannot start or reach is a one-line ValueError naming it. A Ray this
    process did not start is left running."""
    if not address:
        yield
        return
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False, ignore_reinit_error=True)
        except Exception as e:  # whatever Ray raises for a bad address: one line naming it
            raise ValueError(f"--ray {address}: cannot start or reach Ray ({type(e).__name__}: {first_line(e)})") from None
    try:
        yield
    finally:
        if started_here:
            ray.shutdown()


def _execute_ray(tasks, address: str, bar):
    import ray

    remote = ray.remote(_worker_task)
    pending = [remote.remote(t) for t in tasks]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])
        bar.update()
