#!/usr/bin/env python
"""The main job on a small embedded default (``make demo``).

1. Shapes: instances of every category -> a contact sheet (one row per category), their meshes
   (.obj, metres) and a JSON manifest.
2. Scenes: a small held-out (test-split, unseen instances) CAMERA25-style scene set in the NOCS
   layout, and a preview image (colour, depth, mask and NOCS side by side for a few frames).
3. Pose: the shipped SSP-Pose checkpoint evaluated on that set with the NOCS protocol
   (scripts/eval.py: metrics table, precision plots, overlays).
4. Grasping: a few episodes of the gt, ssp (refined on the depth image), ssp without refinement
   (``--refine none``) and heuristic policies (scripts/rollout.py).
5. A report: OUT/report.md and OUT/report.html (one self-contained page, images embedded) with the
   contact sheet, the scene preview, the metric table, the precision plot, overlays, the grasp
   table and success plots, and what each shows.

    python scripts/demo.py --out out/demo [--per-category 6] [--scenes 4] [--frames 5] [--episodes 1] [--seed 0]
"""
from __future__ import annotations

import argparse
import base64
import html
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from simdata import camera, categories, nocs_io, shapes
from simdata.generate import run
from simdata.scene import Background, Light, Scene, SceneObject, SupportSurface
from simdata.utils.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from simdata.utils.cli import OneLineParser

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
            atomic_write_text(path, inst.metric_mesh().export(file_type="obj"))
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
    atomic_write_bytes(out / "contact_sheet.png", cv2.imencode(".png", sheet[..., ::-1])[1].tobytes())
    atomic_write_json(out / "shapes_manifest.json", manifest, indent=1)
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
    atomic_write_bytes(path, cv2.imencode(".png", img)[1].tobytes())


SCRIPTS = Path(__file__).resolve().parent
METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")


def _script(name: str, *args) -> None:
    cmd = [sys.executable, str(SCRIPTS / name), *map(str, args)]
    print("$", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)


def _fmt(v) -> str:
    return f"{v:.1f}" if isinstance(v, (int, float)) else str(v)


# --------------------------------------------------------------------------------------------
# The report: one list of sections, rendered as Markdown (report.md) and HTML (report.html)
# --------------------------------------------------------------------------------------------

@dataclass
class Figure:
    """An image of the report: ``path`` relative to the output folder; ``wide`` ones take the
    page's width in HTML, the others half of it (two a row)."""

    path: str
    caption: str
    wide: bool = False


@dataclass
class Section:
    """One part of the report: a title, what it shows (``text``), an optional ``note`` (what was
    run), an optional table (header, rows of cells) and figures."""

    title: str
    text: str
    note: str = ""
    table: tuple[list[str], list[list[str]]] | None = None
    figures: list[Figure] = field(default_factory=list)


def _figures(out: Path, items, wide: bool = False) -> list[Figure]:
    """The (path, caption) items whose file exists, as Figures (a missing plot is left out)."""
    return [Figure(str(p), c, wide) for p, c in items if (out / p).is_file()]


def metrics_table(metrics: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows (mean first, then each class; "absent" for a class without ground truth)
    of an eval.py metrics.json."""
    rows = [["**mean**"] + [_fmt(metrics["mean"][m]) for m in METRICS]]
    for name, row in metrics["per_class"].items():
        rows.append([name] + [_fmt(row[m]) if isinstance(row, dict) else "absent" for m in METRICS])
    return ["class", *METRICS], rows


def grasp_table(rollouts: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """Header and one row per policy of rollout.py summaries: overall success with its 95 %
    interval and episode count, per category, and the failure reasons."""
    cats = sorted({c for s in rollouts.values() for c in s["per_category"]})
    rows = []
    for policy, s in rollouts.items():
        cells = [f"{s['per_category'][c]['success_rate']:.2f}" if c in s["per_category"] else "-" for c in cats]
        fails = ", ".join(f"{k} {v}" for k, v in s["failure_reasons"].items() if v) or "none"
        rows.append([policy, f"{s['success_rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] "
                     f"(n={s['episodes']})", *cells, fails])
    return ["policy", "overall", *cats, "failures"], rows


def report_sections(out: Path, metrics: dict | None, rollouts: dict[str, dict], checkpoint: Path,
                    n_overlays: int = 4) -> list[Section]:
    """What the demo report shows, from the files and summaries the demo wrote into ``out``."""
    sections = [
        Section("Shapes", "Procedurally generated test-split instances (shapes never seen in training), "
                "one row per category, each standing on a board; the label is its size (bounding-box "
                "diagonal). Meshes and parameters: meshes/ and shapes_manifest.json.",
                figures=_figures(out, [("contact_sheet.png", "contact sheet")], wide=True)),
        Section("Scenes", "The held-out scene set in the NOCS CAMERA25 layout (scenes/), first frames: "
                "colour | sensor depth (near blue, far red, black = no depth) | instance mask | NOCS "
                "map (each surface point's coordinate in its object's canonical frame, as colour).",
                figures=_figures(out, [("scenes_preview.png", "scene preview")], wide=True)),
    ]
    if metrics is not None:
        absent = f"; absent: {', '.join(metrics['absent'])}" if metrics.get("absent") else ""
        overlays = sorted((out / "eval" / "overlays").glob("*.png"))[:n_overlays]
        sections += [
            Section("Pose (NOCS protocol, GT masks, held-out test split)",
                    "Mean average precision in percent. IoU25/50/75: a prediction counts when its 3D "
                    "box overlaps the true box by more than 25/50/75 %. n deg m cm: when its rotation "
                    "error is at most n degrees and its translation error at most m cm (symmetric "
                    "objects: the angle of the symmetry axis). The mean is over the classes present.",
                    note=f"Checkpoint: {checkpoint}; {metrics.get('label', '')}; mean over "
                         f"{', '.join(metrics.get('classes', []))}{absent}",
                    table=metrics_table(metrics)),
            Section("Precision curves", "Average precision against the threshold: 3D IoU (left), "
                    "rotation error (middle, translation ignored) and translation error (right, rotation "
                    "ignored); one line per class, dashed: the mean.",
                    figures=_figures(out, [("eval/precision.png", "precision")], wide=True)),
            Section("Pose overlays", "Ground-truth boxes in green, predicted boxes in red, with the "
                    "predicted object axes (x red, y green, z blue), on the first test frames.",
                    figures=_figures(out, [(p.relative_to(out), p.stem) for p in overlays])),
        ]
    if rollouts:
        sections.append(Section(
            "Grasping (grasp_env/CategoryGrasp-v0)",
            "Grasp success of a Franka Panda in pybullet: the object lifted at least 10 cm and held for "
            "1 s. Policies: gt plans from the true pose, ssp from the SSP-Pose estimate refined on the "
            "depth image (the default), ssp+none from the network's estimate alone, heuristic a "
            "top-down grasp at the centroid of "
            "the target's depth points (no pose). Brackets: 95 % Wilson interval over n episodes; the "
            "plots show success per category with the same intervals.",
            table=grasp_table(rollouts),
            figures=_figures(out, [(f"rollout_{p.replace('+', '_')}/success.png", f"success, policy {p}")
                                   for p in rollouts])))
    return sections


def render_markdown(sections: list[Section], out: Path) -> str:
    lines = ["# Demo report", "", f"Output folder: `{out.resolve()}`", ""]
    for sec in sections:
        lines += [f"## {sec.title}", "", sec.text, ""]
        if sec.note:
            lines += [sec.note, ""]
        if sec.table:
            header, rows = sec.table
            lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
            lines += ["| " + " | ".join(r) + " |" for r in rows] + [""]
        lines += [f"![{f.caption}]({f.path})" for f in sec.figures] + ([""] if sec.figures else [])
    return "\n".join(lines)


_HTML_STYLE = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #bbb;padding:.25em .6em;text-align:right}
th:first-child,td:first-child{text-align:left}figure{display:inline-block;margin:.5em 1% .5em 0;vertical-align:top;max-width:48%}
figure.wide{max-width:100%}
img{max-width:100%;height:auto;border:1px solid #ddd}figcaption{font-size:.85em;color:#555}
.note{color:#555;font-size:.9em}"""


def _data_uri(path: Path) -> str:
    mime = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}.get(path.suffix.lower(), "image/png")
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _html_cell(tag: str, text: str) -> str:
    """A table cell; Markdown's **bold** (the mean row) becomes <b>."""
    if len(text) > 4 and text.startswith("**") and text.endswith("**"):
        return f"<{tag}><b>{html.escape(text[2:-2])}</b></{tag}>"
    return f"<{tag}>{html.escape(text)}</{tag}>"


def render_html(sections: list[Section], out: Path) -> str:
    """One self-contained page: the images embedded as base64 data URIs."""
    esc = html.escape
    body = ["<h1>Demo report</h1>", f"<p class=\"note\">Output folder: <code>{esc(str(out.resolve()))}</code></p>"]
    for sec in sections:
        body += [f"<h2>{esc(sec.title)}</h2>", f"<p>{esc(sec.text)}</p>"]
        if sec.note:
            body.append(f"<p class=\"note\">{esc(sec.note)}</p>")
        if sec.table:
            header, rows = sec.table
            body.append("<table><tr>" + "".join(_html_cell("th", h) for h in header) + "</tr>"
                        + "".join("<tr>" + "".join(_html_cell("td", c) for c in r) + "</tr>" for r in rows)
                        + "</table>")
        for f in sec.figures:
            wide = ' class="wide"' if f.wide else ""
            body.append(f"<figure{wide}><img src=\"{_data_uri(out / f.path)}\" alt=\"{esc(f.caption)}\">"
                        f"<figcaption>{esc(f.caption)}</figcaption></figure>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Demo report</title>"
            f"<style>{_HTML_STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(out: Path, metrics: dict | None, rollouts: dict[str, dict], checkpoint: Path) -> tuple[Path, Path]:
    """OUT/report.md and OUT/report.html (self-contained) from the same sections: what was run,
    the NOCS metric table, the grasp success table, the figures and what each means."""
    sections = report_sections(out, metrics, rollouts, checkpoint)
    md, page = out / "report.md", out / "report.html"
    atomic_write_text(md, render_markdown(sections, out))
    atomic_write_text(page, render_html(sections, out))
    return md, page


def main(argv=None) -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       error_prefix="demo.py: ")
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--per-category", type=int, default=6)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=1, help="grasp episodes per category and policy")
    ap.add_argument("--checkpoint", default=None, help="pose checkpoint (default: the shipped one)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    # every argument checked before any work is done or anything written
    from simdata.generate import MAX_FRAMES_PER_SCENE
    from simdata.utils.checks import check_integer

    try:
        for name, lo, hi in (("per_category", 1, None), ("scenes", 1, None), ("frames", 1, MAX_FRAMES_PER_SCENE),
                             ("episodes", 1, None), ("seed", 0, None)):
            check_integer(getattr(args, name), f"--{name.replace('_', '-')}", lo, hi)
    except ValueError as e:
        ap.error(str(e))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        ap.error(f"--out {out}: exists and is not a folder")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        ap.error(f"--checkpoint {args.checkpoint}: no such file")
    from ssp_pose.infer import SHIPPED_CHECKPOINT, load_model

    checkpoint = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    if checkpoint.exists():
        try:  # read (weights_only=True) and fitted to its config before minutes of work
            load_model(checkpoint)
        except ValueError as e:
            ap.error(f"--checkpoint {e}")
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

    metrics = None
    policies = ["gt", "heuristic"]
    if checkpoint.exists():
        _script("eval.py", "--checkpoint", checkpoint, "--data", data, "--split", "test", "--out", out / "eval")
        metrics = json.loads((out / "eval" / "metrics.json").read_text())
        policies[1:1] = ["ssp", "ssp+none"]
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
    md, page = write_report(out, metrics, rollouts, checkpoint)
    print(f"[report] {md}, {page}")
    print(f"demo output: {out.resolve()}")


if __name__ == "__main__":
    main()
