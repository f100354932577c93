#!/usr/bin/env python
"""Build SPD-style labels, frame lists and model pickles from the raw public NOCS download.

    python scripts/prepare_nocs.py --data-root ROOT [--subsets camera_train camera_val real_train real_test]

What SPD's preprocessing does (mentian/object-deformnet ``preprocess/shape_data.py``
``save_nocs_model_to_file`` and ``preprocess/pose_data.py`` ``annotate_camera_train``,
``annotate_real_train``, ``annotate_test_data``), reimplemented on :mod:`simdata.nocs_io`:

Expected layout under ROOT (folder names as SPD's README; ``camera`` / ``real`` also accepted)::

    CAMERA/{train,val}/{scene:05d}/{frame:04d}_{color,coord,depth,mask}.png, _meta.txt
    Real/{train,test}/scene_N/{frame:04d}_...
    obj_models/{train,val}/{synset}/{model_id}/model.obj        (CAMERA, stored z-flipped)
    obj_models/{real_train,real_test}/{name}.obj and {name}.txt  (REAL, metric; .txt = bbox extents)
    gts/{val,real_test}/results_{val|real_test}_{scene}_{frame}.pkl   (optional, NOCS gts.zip)

Models (one pickle a subset, model id -> (1024, 3) float64 points, NOCS scale):
    3 x 1024 area-uniform surface samples (trimesh, seeded per model id), then 1024 by farthest
    point sampling from the first sample (SPD: ``fps=True, ratio=3``). CAMERA models are multiplied
    by [1, 1, -1] (their OBJ is stored z-flipped); REAL models are divided by the norm of their
    ``.txt`` extents. Mugs (synset 03797390 / name containing "mug") are re-centred on the body axis
    as SPD: shift T0 = ((min z - max z) / 2 - min x, 0, 0) (six CAMERA models use SPD's hand-measured
    shifts), then scaled by s0 = 1 / ||2 max|p + T0| ||; ``mug_meta.pkl`` gets model -> [T0, s0] and
    the pickle holds s0 (p + T0). SPD's broken mug b9be7cfe653740eb7633a2dd89cec754 is skipped.

Labels (``{frame}_label.pkl``), per frame, as SPD's ``process_data``:
    instances: meta lines with class 1..6 present in the mask (not that mug), box [y1, x1, y2, x2]
    (exclusive ends); an instance with fewer than 64 mask pixels with depth is left out, and the
    whole frame if any box is wider than 600 or taller than 440 px. Pose:
    * CAMERA train: RANSAC-Umeyama (:func:`ssp_pose.align.ransac_umeyama`, SPD's thresholds)
      between the NOCS points c = coord - 0.5 and the back-projected depth (m); a frame whose
      alignment fails is dropped (SPD);
    * CAMERA val / REAL test: the NOCS gts pickle's ``gt_RTs`` when present (matched by class and
      box, L1 <= 5 px, as SPD; handle visibility copied), else the same alignment and handle 1;
    * REAL train: alignment (SPD instead runs PnP with the scale fixed to the model's; the NOCS
      real scans are metric, so the two agree up to the depth noise).
    Mugs re-labelled: t <- t - s R T0, s <- s / s0. Test subsets add ``size`` (2 max|model| of the
    subset's pickle), ``poses`` (4 x 4 sRT) and ``handle_visibility``; their ``class_ids`` is an
    array, train's a list (SPD's types).

Lists: ``CAMERA/train_list.txt``, ``CAMERA/val_list.txt``, ``Real/train_list.txt``,
``Real/test_list.txt``: the frames that got a label (``train/00000/0000``), written atomically.
Frames missing any of the four input files are skipped and counted (CAMERA val has thousands,
SPD skips them too); ``--strict`` turns every skipped frame into an error.
"""
from __future__ import annotations

import argparse
import sys
import zlib
from dataclasses import dataclass
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from simdata import categories, nocs_io
from simdata.camera import CAMERA25_K, REAL275_K, backproject
from simdata.utils.checks import check_workers
from ssp_pose.align import AlignmentError, ransac_umeyama

N_MODEL_POINTS = 1024
FPS_RATIO = 3
#: SPD drops this CAMERA mug everywhere ("improper model").
BAD_MODEL_IDS = frozenset({"b9be7cfe653740eb7633a2dd89cec754"})
#: SPD's hand-measured body-axis shifts for six CAMERA mugs (shape_data.py ``special_cases``).
MUG_SPECIAL_SHIFTS = {
    "3a7439cfaa9af51faf1af397e14a566d": (0.115, 0.0, 0.0),
    "5b0c679eb8a2156c4314179664d18101": (0.083, 0.0, -0.044),
    "649a51c711dc7f3b32e150233fdd42e9": (0.0, 0.0, -0.017),
    "bf2b5e941b43d030138af902bc222a59": (0.0534, 0.0, 0.0),
    "ca198dc3f7dc0cacec6338171298c66b": (0.120, 0.0, 0.0),
    "f42a9784d165ad2f5e723252788c3d6e": (0.117, 0.0, -0.026),
}
FRAME_INPUTS = ("depth.png", "mask.png", "coord.png", "meta.txt")
MUG = categories.get("mug")
SYNSET_TO_CLASS = {c.synset: c.class_id for c in categories.CATEGORIES}
#: SPD matches a label instance to a NOCS gts instance when the boxes differ by <= this (L1, px).
GTS_BOX_TOLERANCE = 5


@dataclass(frozen=True)
class Subset:
    name: str
    source: tuple[str, ...]  # accepted folder names under the root, preferred first
    split: str
    K: np.ndarray
    model_subset: str  # folder under obj_models and name of its pickle
    pickle_name: str
    is_test: bool
    gts_name: str | None  # NOCS gts folder / file tag

    @property
    def synthetic(self) -> bool:
        return self.source[0] == "CAMERA"


SUBSETS = {
    "camera_train": Subset("camera_train", ("CAMERA", "camera"), "train", CAMERA25_K, "train",
                           "camera_train.pkl", False, None),
    "camera_val": Subset("camera_val", ("CAMERA", "camera"), "val", CAMERA25_K, "val",
                         "camera_val.pkl", True, "val"),
    "real_train": Subset("real_train", ("Real", "real"), "train", REAL275_K, "real_train",
                         "real_train.pkl", False, None),
    "real_test": Subset("real_test", ("Real", "real"), "test", REAL275_K, "real_test",
                        "real_test.pkl", True, "real_test"),
}


# ----------------------------------------------------------------------------- models


def farthest_point_sample(points: np.ndarray, n: int) -> np.ndarray:
    """Indices (n,) of a farthest point sample of (M, 3) ``points``, starting from point 0."""
    m = len(points)
    if n > m:
        raise ValueError(f"cannot pick {n} farthest points out of {m}")
    idx = np.zeros(n, dtype=np.int64)
    dist = np.sum((points - points[0]) ** 2, axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.sum((points - points[idx[i]]) ** 2, axis=1))
    return idx


def sample_model_points(path: Path, n: int, seed: int) -> np.ndarray:
    """(n, 3) float64 surface points of the OBJ at ``path`` as stored (no flip, no scaling)."""
    import trimesh

    if not path.is_file():
        raise ValueError(f"{path}: model file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    except Exception as e:  # trimesh raises many types on a broken file
        raise ValueError(f"{path}: cannot load mesh ({type(e).__name__}: {e})") from e
    if len(getattr(mesh, "faces", ())) == 0 or mesh.area <= 0:
        raise ValueError(f"{path}: mesh has no faces with area")
    dense, _ = trimesh.sample.sample_surface(mesh, FPS_RATIO * n, seed=np.random.default_rng(seed))
    return np.asarray(dense[farthest_point_sample(dense, n)], dtype=np.float64)


def mug_recentre(points: np.ndarray, model_id: str, special: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """SPD's mug re-centring: (s0 (p + T0), T0 (3,), s0)."""
    if special and model_id in MUG_SPECIAL_SHIFTS:
        shift = np.array(MUG_SPECIAL_SHIFTS[model_id], dtype=np.float64)
    else:
        # Handle toward +x, body round: the body axis lies half the body depth (z extent) in from
        # the body's -x side.
        shift_x = (points[:, 2].min() - points[:, 2].max()) / 2.0 - points[:, 0].min()
        shift = np.array([shift_x, 0.0, 0.0])
    shifted = points + shift
    s0 = 1.0 / float(np.linalg.norm(2.0 * np.abs(shifted).max(axis=0)))
    return shifted * s0, shift, s0


def _seed_for(seed: int, key: str) -> list[int]:
    return [int(seed), zlib.crc32(key.encode())]


def build_models(root: Path, subset: Subset, seed: int, n_points: int = N_MODEL_POINTS, log=print) -> tuple[dict, dict]:
    """Sample the subset's models; returns (model id -> points, mug model id -> [T0, s0])."""
    model_dir = root / "obj_models" / subset.model_subset
    if not model_dir.is_dir():
        raise ValueError(f"{model_dir}: model folder not found (unpack obj_models.zip under the data root)")
    models, mug_meta = {}, {}
    if subset.synthetic:
        for cat in categories.CATEGORIES:
            synset_dir = model_dir / cat.synset
            if not synset_dir.is_dir():
                log(f"[models] {subset.name}: no folder {synset_dir} ({cat.name}), skipped")
                continue
            for inst_dir in sorted(p for p in synset_dir.iterdir() if p.is_dir()):
                model_id = inst_dir.name
                if model_id in BAD_MODEL_IDS:
                    continue
                pts = sample_model_points(inst_dir / "model.obj", n_points, _seed_for(seed, model_id))
                pts = pts * np.array([1.0, 1.0, -1.0])  # CAMERA OBJs are stored z-flipped
                if cat.class_id == MUG.class_id:
                    pts, shift, s0 = mug_recentre(pts, model_id, special=True)
                    mug_meta[model_id] = [shift, s0]
                models[model_id] = pts
    else:
        for obj in sorted(model_dir.glob("*.obj")):
            name = obj.stem
            extents_path = obj.with_suffix(".txt")
            if not extents_path.is_file():
                raise ValueError(f"{extents_path}: bounding-box extents file not found (needed to scale {obj})")
            extents = np.loadtxt(extents_path, dtype=np.float64).reshape(-1)
            if extents.shape != (3,) or not np.all(extents > 0):
                raise ValueError(f"{extents_path}: expected 3 positive extents, got {extents.tolist()}")
            pts = sample_model_points(obj, n_points, _seed_for(seed, name)) / np.linalg.norm(extents)
            if "mug" in name:
                pts, shift, s0 = mug_recentre(pts, name, special=False)
                mug_meta[name] = [shift, s0]
            models[name] = pts
    if not models:
        raise ValueError(f"{model_dir}: no models found")
    return models, mug_meta


# ----------------------------------------------------------------------------- frames


def source_dir(root: Path, subset: Subset) -> Path:
    for name in subset.source:
        if (root / name).is_dir():
            return root / name
    raise ValueError(f"{root / subset.source[0]}: folder not found (also tried {list(subset.source[1:])})")


def list_frames(root: Path, subset: Subset) -> tuple[Path, list[str]]:
    """(source folder, frame entries ``split/scene/frame``) of every frame with a meta file."""
    src = source_dir(root, subset)
    split_dir = src / subset.split
    if not split_dir.is_dir():
        raise ValueError(f"{split_dir}: folder not found")
    entries = []
    for scene in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        for meta in sorted(scene.glob("*_meta.txt")):
            entries.append(f"{subset.split}/{scene.name}/{meta.name[: -len('_meta.txt')]}")
    return src, entries


def _instances(prefix: str, depth_mm: np.ndarray, mask: np.ndarray, meta):
    """SPD's ``process_data`` selection. Returns None for a rejected frame, else a list of
    (MetaLine, instance mask, valid mask, bbox)."""
    present = set(int(v) for v in np.unique(mask)) - {nocs_io.BACKGROUND}
    if nocs_io.BACKGROUND not in mask:
        raise ValueError(f"{prefix}_mask.png: no background (255) pixel")
    out = []
    for m in sorted(meta, key=lambda m: m.instance_id):
        if m.class_id == categories.BACKGROUND_ID or m.instance_id not in present:
            continue
        if m.model_id in BAD_MODEL_IDS:
            continue
        if m.class_id not in categories.BY_ID:
            raise ValueError(f"{prefix}_meta.txt: instance {m.instance_id} has class id {m.class_id}")
        inst = mask == m.instance_id
        bbox = nocs_io.mask_bbox(mask, m.instance_id)
        if bbox[3] - bbox[1] > nocs_io.MAX_BOX_WIDTH or bbox[2] - bbox[0] > nocs_io.MAX_BOX_HEIGHT:
            return None  # object fills the image: a CAMERA rendering error, frame dropped
        valid = inst & (depth_mm > 0)
        if valid.sum() < nocs_io.MIN_LABEL_PIXELS:
            continue
        out.append((m, inst, valid, bbox))
    return out


def _gts_path(gts_dir: Path, subset: Subset, entry: str) -> Path:
    _, scene, frame = entry.split("/")
    return gts_dir / subset.gts_name / f"results_{subset.gts_name}_{scene}_{frame}.pkl"


def _gts_poses(path: Path, rows, mask, meta) -> tuple[list[np.ndarray], np.ndarray]:
    """sRT (4, 4) and handle visibility of each row from a NOCS gts pickle.

    Matched as SPD does (same class, boxes within 5 px L1) when the pickle has ``gt_class_ids``
    and ``gt_bboxes``; otherwise by position in the NOCS loader's instance order (the
    non-distractor instances present in the mask, by id).
    """
    gts = nocs_io.read_pickle(path)
    rts = np.asarray(gts.get("gt_RTs"))
    if rts.ndim != 3 or rts.shape[1:] != (4, 4):
        raise ValueError(f"{path}: gt_RTs must be (N, 4, 4), got {rts.shape}")
    handles = gts.get("gt_handle_visibility", gts.get("handle_visibility"))
    handles = np.ones(len(rts), dtype=np.int64) if handles is None else np.asarray(handles).reshape(-1)
    if len(handles) != len(rts):
        raise ValueError(f"{path}: {len(handles)} handle visibilities for {len(rts)} gt_RTs")
    if "gt_class_ids" in gts and "gt_bboxes" in gts:
        cls = np.asarray(gts["gt_class_ids"]).reshape(-1)
        boxes = np.asarray(gts["gt_bboxes"]).reshape(-1, 4)
        match = []
        for m, _, _, bbox in rows:
            j = next((j for j in range(len(cls)) if cls[j] == m.class_id and j not in match
                      and np.abs(boxes[j].astype(np.int64) - bbox).sum() <= GTS_BOX_TOLERANCE), -1)
            if j < 0:
                raise ValueError(f"{path}: no ground truth matches instance {m.instance_id} "
                                 f"(class {m.class_id}, box {bbox.tolist()})")
            match.append(j)
    else:
        present = set(int(v) for v in np.unique(mask))
        order = [m.instance_id for m in sorted(meta, key=lambda m: m.instance_id)
                 if m.class_id != categories.BACKGROUND_ID and m.instance_id in present]
        if len(order) != len(rts):
            raise ValueError(f"{path}: {len(rts)} gt_RTs for {len(order)} instances in the frame")
        match = [order.index(m.instance_id) for m, _, _, _ in rows]
    return [rts[j] for j in match], handles[match].astype(np.int64)


@dataclass(frozen=True)
class FrameJob:
    prefix: str  # path without the _suffix
    entry: str
    subset: Subset
    seed: int
    gts_dir: str | None
    mug_meta: dict
    sizes: dict | None  # model id -> (3,) NOCS size, test subsets only


def label_frame(job: FrameJob) -> tuple[str, dict | None, str]:
    """(entry, label or None, reason when None) of one frame; raises ValueError on bad files."""
    prefix = job.prefix
    missing = [s for s in FRAME_INPUTS if not Path(f"{prefix}_{s}").is_file()]
    if missing:
        return job.entry, None, f"missing {', '.join(f'{prefix}_{s}' for s in missing)}"
    depth_mm = nocs_io.read_depth(f"{prefix}_depth.png")
    mask = nocs_io.read_mask(f"{prefix}_mask.png")
    coord = nocs_io.read_coord(f"{prefix}_coord.png")
    meta = nocs_io.read_meta(f"{prefix}_meta.txt")
    if depth_mm.shape != mask.shape or coord.shape[:2] != mask.shape:
        raise ValueError(f"{prefix}: depth {depth_mm.shape}, mask {mask.shape} and coord "
                         f"{coord.shape[:2]} sizes differ")
    rows = _instances(prefix, depth_mm, mask, meta)
    if rows is None:
        return job.entry, None, "an instance box fills the image (rendering error)"
    if not rows:
        return job.entry, None, "no instance with enough depth"
    depth_m = depth_mm.astype(np.float64) / 1000.0

    gts_file = _gts_path(Path(job.gts_dir), job.subset, job.entry) if job.gts_dir and job.subset.gts_name else None
    if gts_file is not None and gts_file.is_file():
        srts, handles = _gts_poses(gts_file, rows, mask, meta)
        poses = []
        for srt in srts:
            s = float(np.cbrt(np.linalg.det(srt[:3, :3])))
            poses.append((s, srt[:3, :3] / s, srt[:3, 3].astype(np.float64)))
    else:
        rng = np.random.default_rng(_seed_for(job.seed, job.entry))
        poses = []
        for m, _, valid, _ in rows:
            pts = backproject(depth_m, job.subset.K, valid)
            nocs = np.clip(coord[valid].astype(np.float64), 0.0, 1.0) - 0.5
            try:
                s, R, t, _ = ransac_umeyama(nocs, pts, rng)
            except AlignmentError as e:
                return job.entry, None, f"alignment of instance {m.instance_id} failed: {e}"
            poses.append((s, R, t))
        handles = np.ones(len(rows), dtype=np.int64)

    scales, rots, trans, sizes, srts = [], [], [], [], []
    for (m, _, _, _), (s, R, t) in zip(rows, poses):
        if m.class_id == MUG.class_id:
            if m.model_id not in job.mug_meta:
                raise ValueError(f"mug_meta.pkl has no entry for mug {m.model_id!r} ({prefix}_meta.txt): "
                                 "build the models of this subset first")
            T0 = np.asarray(job.mug_meta[m.model_id][0], dtype=np.float64).reshape(3)
            s0 = float(job.mug_meta[m.model_id][1])
            t = t - s * R @ T0
            s = s / s0
        scales.append(s)
        rots.append(R)
        trans.append(t)
        if job.subset.is_test:
            if m.model_id not in job.sizes:
                raise ValueError(f"{job.subset.pickle_name} has no points of model {m.model_id!r} "
                                 f"({prefix}_meta.txt)")
            sizes.append(job.sizes[m.model_id])
            srt = np.eye(4)
            srt[:3, :3], srt[:3, 3] = s * R, t
            srts.append(srt)
    k = len(rows)
    class_ids = [int(r[0].class_id) for r in rows]
    label = {
        "class_ids": np.array(class_ids, dtype=np.int64) if job.subset.is_test else class_ids,
        "bboxes": np.array([r[3] for r in rows], dtype=np.int32).reshape(k, 4),
        "scales": np.array(scales, dtype=np.float32),
        "rotations": np.array(rots, dtype=np.float32).reshape(k, 3, 3),
        "translations": np.array(trans, dtype=np.float32).reshape(k, 3),
        "instance_ids": [int(r[0].instance_id) for r in rows],
        "model_list": [r[0].model_id for r in rows],
    }
    if job.subset.is_test:
        label["size"] = np.array(sizes, dtype=np.float64).reshape(k, 3)
        label["poses"] = np.array(srts, dtype=np.float32).reshape(k, 4, 4)
        label["handle_visibility"] = handles
    nocs_io.write_label(f"{prefix}_label.pkl", label)
    return job.entry, label, ""


def _label_frame_safe(job: FrameJob):
    try:
        return label_frame(job)
    except ValueError as e:
        return job.entry, None, f"error: {e}"


# ----------------------------------------------------------------------------- driver


def prepare(root, subsets=tuple(SUBSETS), seed: int = 0, strict: bool = False, workers: int = 1,
            gts_dir=None, build_model_pickles: bool = True, n_points: int = N_MODEL_POINTS,
            log=print) -> dict:
    """Run the preprocessing; returns per subset {"labelled": n, "skipped": {entry: reason}}."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--data-root {root}: folder not found")
    unknown = [s for s in subsets if s not in SUBSETS]
    if unknown:
        raise ValueError(f"unknown subset(s) {unknown}: expected some of {list(SUBSETS)}")
    if gts_dir is not None and not Path(gts_dir).is_dir():
        # named on purpose: a typo must not quietly fall back to RANSAC poses
        raise ValueError(f"--gts-dir {gts_dir}: not a folder")
    check_workers(workers, "--workers")
    gts_dir = Path(gts_dir) if gts_dir is not None else root / "gts"
    obj_dir = root / "obj_models"
    mug_meta_path = obj_dir / "mug_meta.pkl"

    # Check every input folder before writing anything.
    frame_lists = {name: list_frames(root, SUBSETS[name]) for name in subsets}

    if build_model_pickles:
        for name in subsets:
            sub = SUBSETS[name]
            models, mugs = build_models(root, sub, seed, n_points, log)
            nocs_io.write_model_points(obj_dir / sub.pickle_name, models)
            if mugs:
                nocs_io.write_mug_meta(mug_meta_path, mugs)
            log(f"[models] {name}: {len(models)} models ({len(mugs)} mugs) -> {obj_dir / sub.pickle_name}")
    mug_meta = nocs_io.read_mug_meta(mug_meta_path) if mug_meta_path.exists() else {}

    report = {}
    for name in subsets:
        sub = SUBSETS[name]
        src, entries = frame_lists[name]
        sizes = None
        if sub.is_test:
            points = nocs_io.read_model_points(obj_dir / sub.pickle_name)
            sizes = {k: 2.0 * np.abs(np.asarray(v)).max(axis=0) for k, v in points.items()}
        jobs = [FrameJob(str(src / e), e, sub, seed, str(gts_dir), mug_meta, sizes) for e in entries]
        fn = label_frame if strict else _label_frame_safe
        if workers > 1:
            with Pool(workers) as pool:
                results = list(pool.imap(fn, jobs, chunksize=16))
        else:
            results = [fn(j) for j in jobs]
        valid = [e for e, label, _ in results if label is not None]
        skipped = {e: why for e, label, why in results if label is None}
        if strict and skipped:
            first = next(iter(skipped.items()))
            raise ValueError(f"{src / first[0]}: {first[1]} ({len(skipped)} frame(s) not labelled)")
        list_path = src / f"{sub.split}_list.txt"
        nocs_io.write_list(list_path, valid)
        if src.name != sub.source[0]:
            log(f"[labels] note: ssp_pose.data.dataset reads {root / sub.source[0]}; rename or link {src} to it")
        log(f"[labels] {name}: {len(valid)} of {len(entries)} frames labelled -> {list_path}"
            + (f"; {len(skipped)} skipped, e.g. {next(iter(skipped.items()))}" if skipped else ""))
        report[name] = {"labelled": len(valid), "skipped": skipped, "list": str(list_path)}
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", required=True, type=Path, help="folder holding CAMERA/, Real/, obj_models/")
    parser.add_argument("--subsets", nargs="+", default=list(SUBSETS), choices=list(SUBSETS))
    parser.add_argument("--seed", type=int, default=0, help="seed of point sampling and RANSAC")
    parser.add_argument("--workers", type=int, default=1, help="processes for labelling frames")
    parser.add_argument("--gts-dir", type=Path, default=None, help="NOCS gts folder (default ROOT/gts)")
    parser.add_argument("--skip-models", action="store_true",
                        help="reuse existing obj_models/*.pkl and mug_meta.pkl instead of resampling")
    parser.add_argument("--strict", action="store_true", help="fail on the first frame that cannot be labelled")
    args = parser.parse_args(argv)
    try:
        prepare(args.data_root, args.subsets, seed=args.seed, strict=args.strict, workers=args.workers,
                gts_dir=args.gts_dir, build_model_pickles=not args.skip_models)
    except ValueError as e:
        print(f"prepare_nocs: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
