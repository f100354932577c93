#!/usr/bin/env python
"""The main job on a small embedded default (``make demo``).

1. Shapes: instances of every category -> a contact sheet (one row per category), their meshes
   (.obj, metres) and a JSON manifest.
2. Scenes: a small held-out (test-split, unseen instances) CAMERA25-style scene set in the NOCS
   layout, and a preview image (colour, depth, mask and NOCS side by side for a few frames).
3. Pose: the shipped SSP-Pose checkpoint evaluated on that set with the NOCS protocol
   (scripts/eval.py: metrics table, precision plots, overlays).
4. Grasping: a few episodes of the gt, ssp, ssp + depth refinement (``--refine icp``) and
   heuristic policies (scripts/rollout.py).
5. A report folder: OUT/report.md with the metric table, the success table and the plots.

    python scripts/demo.py --out out/demo [--per-category 6] [--scenes 4] [--frames 5] [--episodes 1] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from simdata import camera, categories, nocs_io, shapes
from simdata.generate import run
from simdata.scene import Background, Light, Scene, SceneObject, SupportSurface

# NOCS y up -> world z up, keeping NOCS +x as world +x (the mug's handle, the camera's lens).
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def render_instance(renderer, inst: shapes.ShapeInstance, size: int) -> np.ndarray:
    """A 3/4 view of one instance standing on a plain board."""
    pose = np.eye(4)
    pose[:3, :3] = Y_UP_TO_Z_UP
    pose[2, 3] = inst.size_m[1] / 2
    support = SupportSurface("table", (2.0, 2.0), 0.02, (0.85, 0.85, 0.82), "plain", 0, 0.1)
    light = Light("directional", (1, 1, 1), 4.0, tuple(np.array([-0.4, 0.5, -1.0]) / np.linalg.norm([-0.4, 0.5, -1.0])), (0, 0, 1))
    scene = Scene([SceneObject(inst, 1, pose)], support, [light], (0.35, 0.35, 0.35), Background("procedural", 7),
                  shadows=False)
    target = np.array([0.0, 0.0, inst.size_m[1] / 2])
    direction = np.array([0.8, -0.9, 0.75])
    eye = target + direction / np.linalg.norm(direction) * 1.35 * inst.scale_m
    frame = renderer.render(scene, camera.look_at(eye, target))
    return frame.color


def contact_sheet(out: Path, per_category: int, seed: int, tile: int = 160) -> dict:
    from simdata.render import Renderer

    K = camera.scale_intrinsics(camera.CAMERA25_K, tile / 640, tile / 640)
    K[1, 2] = (tile - 1) / 2  # square tiles
    renderer = Renderer(tile, tile, K)
    rows, manifest = [], {"seed": seed, "split": "test", "instances": []}
    mesh_dir = out / "meshes"
    for cat in categories.CATEGORIES:
        tiles = []
        for k in range(per_category):
            inst = shapes.generate(cat.name, seed + k, "test")
            img = render_instance(renderer, inst, tile)
            cv2.putText(img, f"{inst.scale_m * 100:.0f} cm", (4, tile - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1)
            tiles.append(img)
            path = mesh_dir / cat.name / f"{inst.instance_id}.obj"
            path.parent.mkdir(parents=True, exist_ok=True)
            nocs_io.atomic_write_bytes(path, inst.metric_mesh().export(file_type="obj").encode())
            manifest["instances"].append({
                "category": cat.name, "class_id": cat.class_id, "instance_id": inst.instance_id,
                "scale_m": inst.scale_m, "size_m": inst.size_m.tolist(), "params": inst.params,
                "parts": list(inst.part_names), "mesh": str(path.relative_to(out)),
            })
        label = np.full((tile, 90, 3), 255, np.uint8)
        cv2.putText(label, cat.name, (6, tile // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
        rows.append(np.hstack([label] + tiles))
    renderer.close()
    sheet = np.vstack(rows)
    nocs_io.atomic_write_bytes(out / "contact_sheet.png", cv2.imencode(".png", sheet[..., ::-1])[1].tobytes())
    nocs_io.atomic_write_bytes(out / "shapes_manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return manifest


def preview(root: Path, split: str, path: Path, n_frames: int = 3) -> None:
    """Colour | depth | mask | NOCS for the first frames of a generated set, one row per frame."""
    rows = []
    for entry in nocs_io.read_list(root / "CAMERA" / f"{split}_list.txt")[:n_frames]:
        prefix = root / "CAMERA" / entry
        color = cv2.imread(f"{prefix}_color.png")
        depth = nocs_io.read_depth(f"{prefix}_depth.png").astype(np.float32)
        valid = depth > 0
        lo, hi = (np.percentile(depth[valid], [1, 99]) if valid.any() else (0, 1))
        depth_vis = cv2.applyColorMap((np.clip((depth - lo) / max(hi - lo, 1), 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        depth_vis[~valid] = 0
        mask = nocs_io.read_mask(f"{prefix}_mask.png")
        mask_vis = cv2.applyColorMap((mask.astype(np.int32) * 47 % 256).astype(np.uint8), cv2.COLORMAP_HSV)
        mask_vis[mask == 255] = 0
        coord = cv2.imread(f"{prefix}_coord.png")
        rows.append(np.hstack([color, depth_vis, mask_vis, coord]))
    img = np.vstack(rows)
    img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    nocs_io.atomic_write_bytes(path, cv2.imencode(".png", img)[1].tobytes())


SCRIPTS = Path(__file__).resolve().parent
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")


def _script(name: str, *args) -> None:
    cmd = [sys.executable, str(SCRIPTS / name), *map(str, args)]
    print("$", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)


def _fmt(v) -> str:
    return f"{v:.1f}" if isinstance(v, (int, float)) else str(v)


def write_report(out: Path, metrics: dict | None, rollouts: dict[str, dict], checkpoint: Path) -> Path:
    """OUT/report.md: what was run, the NOCS metric table, the grasp success table, the plots."""
    lines = ["# Demo report", "", f"Output folder: `{out.resolve()}`", "",
             "## Shapes and scenes", "", "![contact sheet](contact_sheet.png)", "",
             "![scenes](scenes_preview.png)", ""]
    if metrics is not None:
        lines += ["## Pose (NOCS protocol, GT masks, held-out test split)", "",
                  f"Checkpoint: `{checkpoint}`; {metrics.get('label', '')}; "
                  f"mean over {', '.join(metrics.get('classes', []))}"
                  + (f"; absent: {', '.join(metrics['absent'])}" if metrics.get("absent") else ""), "",
                  "| class | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|"]
        lines.append("| **mean** | " + " | ".join(_fmt(metrics["mean"][m]) for m in METRICS) + " |")
        for name, row in metrics["per_class"].items():
            cells = [_fmt(row[m]) if isinstance(row, dict) else "absent" for m in METRICS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", "![precision](eval/precision.png)", ""]
    if rollouts:
        cats = sorted({c for s in rollouts.values() for c in s["per_category"]})
        lines += ["## Grasping (grasp_env/CategoryGrasp-v0)", "",
                  "| policy | overall | " + " | ".join(cats) + " | failures |", "|---" * (len(cats) + 3) + "|"]
        for policy, s in rollouts.items():
            cells = [f"{s['per_category'][c]['success_rate']:.2f}" if c in s["per_category"] else "-" for c in cats]
            fails = ", ".join(f"{k} {v}" for k, v in s["failure_reasons"].items() if v) or "none"
            lines.append(f"| {policy} | {s['success_rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] "
                         f"(n={s['episodes']}) | " + " | ".join(cells) + f" | {fails} |")
        lines += [""] + [f"![{p}](rollout_{p.replace('+', '_')}/success.png)" for p in rollouts] + [""]
    path = out / "report.md"
    nocs_io.atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--per-category", type=int, default=6)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=1, help="grasp episodes per category and policy")
    ap.add_argument("--checkpoint", default=None, help="pose checkpoint (default: the shipped one)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    manifest = contact_sheet(out, args.per_category, args.seed)
    print(f"[shapes] {len(manifest['instances'])} instances -> {out / 'contact_sheet.png'}, "
          f"{out / 'meshes'}, {out / 'shapes_manifest.json'} ({time.time() - start:.0f} s)", flush=True)
    data = out / "scenes"
    result = run(data, args.scenes, args.frames, args.seed, "test", resume=(data / "CAMERA" / "test").exists())
    preview(data, "test", out / "scenes_preview.png")
    print(f"[scenes] {result['frames']} frames of {args.scenes} test scenes -> {data} "
          f"({result['fps']:.2f} frames/s); preview {out / 'scenes_preview.png'}", flush=True)

    from ssp_pose.infer import SHIPPED_CHECKPOINT

    checkpoint = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    metrics = None
    policies = ["gt", "heuristic"]
    if checkpoint.exists():
        _script("eval.py", "--checkpoint", checkpoint, "--data", data, "--split", "test", "--out", out / "eval")
        metrics = json.loads((out / "eval" / "metrics.json").read_text())
        policies[1:1] = ["ssp", "ssp+icp"]
    else:
        print(f"[pose] no checkpoint at {checkpoint}: skipping the pose evaluation and the ssp policy")
    rollouts = {}
    for policy in policies:
        name, _, refine = policy.partition("+")
        extra = ["--checkpoint", checkpoint] if name == "ssp" else []
        extra += ["--refine", refine] if refine else []
        folder = out / f"rollout_{policy.replace('+', '_')}"
        _script("rollout.py", "--policy", name, "--episodes", args.episodes, "--seed", args.seed,
                "--out", folder, *extra)
        rollouts[policy] = json.loads((folder / "summary.json").read_text())
    report = write_report(out, metrics, rollouts, checkpoint)
    print(f"[report] {report}")
    print(f"demo output: {out.resolve()}")


if __name__ == "__main__":
    main()
