#!/usr/bin/env python
"""Scene-generation speed: frames per second for full 640x480 output with one worker and two, the
time per stage (physics, render, noise, encoding + writing; summed over workers), and the
generator's frames/s per core as a share of a ceiling probe's, measured in the same run.

    python bench/generate.py [--scenes 16] [--frames 10] [--shadows] [--probe-frames 40]

The ceiling probe is what rasterisation plus encoding alone costs on this machine: a fixed scene
of five objects and a table (no physics, no noise, meshes uploaded once), and per frame a lit
colour pass, a flat NOCS pass (NOCS coordinates as vertex colours), a segmentation pass, and five
PNGs encoded with OpenCV's defaults (colour, depth, clean depth, mask, NOCS).

One worker is measured in turns with the probe in this process (a scene of the generator, then as
many probe frames, and so on), so both see the same machine load, which drifts during a run on a
shared machine. Two workers (``simdata.generate.run(workers=2)``) are compared with the probe run
alone just before and just after.

Shapes are generated (and their convex pieces built) once per worker process and cached, as in a
real run; the first scenes of a run pay for that, so use several scenes.
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from simdata.generate import MAX_FRAMES_PER_SCENE, GenerateConfig, run  # noqa: E402
from simdata.utils.checks import check_integer  # noqa: E402
from simdata.utils.cli import OneLineParser  # noqa: E402

PROBE_CATEGORIES = ("bottle", "bowl", "can", "mug", "camera")
STAGES = ("physics", "render", "noise", "write")


def _probe_scene():
    """(pyrender scene, seg node map, camera node, K) of the fixed probe scene."""
    import pyrender
    import trimesh
    from scipy.spatial.transform import Rotation

    from simdata import shapes
    from simdata.camera import CAMERA25_K

    g = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.2, 0.2, 0.2])
    nocs = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
    table = trimesh.creation.box((1.2, 1.2, 0.04))
    table.apply_translation((0, 0, -0.02))
    seg = {g.add(pyrender.Mesh.from_trimesh(table, smooth=False)): (0, 0, 2)}
    up = Rotation.from_euler("x", 90, degrees=True)
    for k, name in enumerate(PROBE_CATEGORIES):
        inst = shapes.generate(name, 0, "train")
        s = inst.scale_m
        angle = 2 * np.pi * k / len(PROBE_CATEGORIES)
        pose = np.eye(4)
        pose[:3, :3] = (Rotation.from_euler("z", angle) * up).as_matrix() * s
        pose[:3, 3] = [0.22 * np.cos(angle), 0.22 * np.sin(angle), -(up.apply(inst.mesh.vertices)[:, 2].min()) * s]
        seg[g.add(pyrender.Mesh.from_trimesh(inst.mesh, smooth=False), pose=pose)] = (k + 1, 1, 1)
        coloured = inst.mesh.copy()
        coloured.visual = trimesh.visual.ColorVisuals(
            coloured, vertex_colors=np.clip((inst.mesh.vertices + 0.5) * 255, 0, 255).astype(np.uint8))
        nocs.add(pyrender.Mesh.from_trimesh(coloured, smooth=False), pose=pose)
    light = np.eye(4)
    light[:3, :3] = Rotation.from_euler("x", -40, degrees=True).as_matrix()
    g.add(pyrender.DirectionalLight(color=np.ones(3), intensity=3.0), pose=light)
    K = CAMERA25_K
    cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.05, zfar=20.0)
    return g, nocs, seg, g.add(cam), nocs.add(cam)


class CeilingProbe:
    """The probe's scene and renderer (see the module docstring), built once; :meth:`run` draws
    and encodes frames and returns the seconds they took."""

    def __init__(self):
        import pyrender

        self.g, self.nocs, self.seg, self.cam_g, self.cam_n = _probe_scene()
        self.osr = pyrender.OffscreenRenderer(640, 480)
        self.count = 0
        self.run(3)  # warm-up: shader compilation, uploads

    def close(self) -> None:
        self.osr.delete()

    def run(self, frames: int) -> float:
        t0 = time.perf_counter()
        for _ in range(frames):
            self._frame(self.count)
            self.count += 1
        return time.perf_counter() - t0

    def _frame(self, i: int) -> None:
        import cv2
        import pyrender

        from simdata.camera import look_at, opencv_to_opengl

        g, nocs, osr = self.g, self.nocs, self.osr
        az = 2 * np.pi * i / 40
        eye = np.array([0.8 * np.cos(az), 0.8 * np.sin(az), 0.6])
        pose = opencv_to_opengl(look_at(eye, np.zeros(3)))
        g.set_pose(self.cam_g, pose)
        nocs.set_pose(self.cam_n, pose)
        color, _ = osr.render(g, flags=pyrender.RenderFlags.RGBA)
        coord, _ = osr.render(nocs, flags=pyrender.RenderFlags.FLAT)
        labels, depth = osr.render(g, flags=pyrender.RenderFlags.SEG, seg_node_map=self.seg)
        depth_mm = np.round(depth * 1000).astype(np.uint16)
        for img in (color[..., :3], depth_mm, depth_mm, labels[..., 0], coord[..., :3]):
            ok, _ = cv2.imencode(".png", np.ascontiguousarray(img))
            assert ok


def ceiling_probe(frames: int) -> float:
    """Frames/s of the probe at 640x480 in this process."""
    probe = CeilingProbe()
    try:
        return frames / probe.run(frames)
    finally:
        probe.close()


def interleaved_share(scenes: int, frames: int, config: GenerateConfig) -> tuple[float, float, dict]:
    """(generator frames/s, probe frames/s, generator time per stage in s), one worker, measured in
    turns in this process: one scene of the generator, then as many probe frames, and so on, so
    that both see the same load (the machine's load drifts within a run)."""
    from simdata.generate import generate_scene

    probe = CeilingProbe()
    gen_s = probe_s = 0.0
    written = 0
    stages = dict.fromkeys(STAGES, 0.0)
    cache: dict = {}
    try:
        with tempfile.TemporaryDirectory() as d:
            generate_scene(d, "train", scenes, 1, 1, config, cache)  # warm-up: GL context, shaders
            for i in range(scenes):
                t0 = time.perf_counter()
                stats = generate_scene(d, "train", i, 0, frames, config, cache)
                gen_s += time.perf_counter() - t0
                written += stats["frames_written"]
                for k in STAGES:
                    stages[k] += stats[k]
                probe_s += probe.run(frames)
    finally:
        probe.close()
    return written / gen_s, scenes * frames / probe_s, stages


def _stages(b: dict) -> str:
    total = sum(b.values()) or 1.0
    return ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in b.items())
def main() -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       error_prefix="generate.py: ")
    ap.add_argument("--scenes", type=int, default=16, help=">= 1")
    ap.add_argument("--frames", type=int, default=10, help=f"frames a scene, 1..{MAX_FRAMES_PER_SCENE}")
    ap.add_argument("--probe-frames", type=int, default=40, help=">= 1")
    ap.add_argument("--shadows", action="store_true", help="render shadow maps (off by default)")
    args = ap.parse_args()
    try:
        for name, v, hi in (("--scenes", args.scenes, None), ("--frames", args.frames, MAX_FRAMES_PER_SCENE),
                            ("--probe-frames", args.probe_frames, None)):
            check_integer(v, name, 1, hi)
    except ValueError as e:
        ap.error(str(e))
    config = GenerateConfig.from_dict({"scene": {"shadows": args.shadows}})
    print(f"{args.scenes} scenes x {args.frames} frames, 640x480, shadows={'on' if args.shadows else 'off'}")
    gen, probe, stages = interleaved_share(args.scenes, args.frames, config)
    print(f"workers=1, in turns with the ceiling probe (5 objects + table; colour, NOCS and label passes; "
          f"5 PNGs): generator {gen:.2f} frames/s, probe {probe:.2f} frames/s: generator = {100 * gen / probe:.0f}% "
          f"of the probe; {_stages(stages)}")
    before = ceiling_probe(args.probe_frames)
    with tempfile.TemporaryDirectory() as d:
        r = run(d, args.scenes, args.frames, seed=0, split="train", workers=2, config=config, progress=False)
    after = ceiling_probe(args.probe_frames)
    per_core = r["fps"] / 2
    print(f"workers=2: {r['frames_written']} frames in {r['wall_s']:.1f} s = {r['fps']:.2f} frames/s "
          f"({per_core:.2f} per core = {100 * per_core / ((before + after) / 2):.0f}% of the probe, measured alone "
          f"before and after: {before:.2f}, {after:.2f} frames/s); {_stages(r['breakdown_s'])}")


if __name__ == "__main__":
    main()
