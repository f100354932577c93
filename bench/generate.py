#!/usr/bin/env python
"""Scene-generation speed: frames per second for full 640x480 output, one worker and two, with the
time breakdown (physics, render, noise, encoding + writing), summed over workers, beside a ceiling
probe measured in the same run.

    python bench/generate.py [--scenes 16] [--frames 10] [--shadows] [--probe-frames 40]

The ceiling probe is what rasterisation plus encoding alone costs on this machine: a fixed scene
of five objects and a table (no physics, no noise, meshes uploaded once), and per frame a lit
colour pass, a flat NOCS pass (NOCS coordinates as vertex colours), a segmentation pass, and five
PNGs encoded with OpenCV's defaults (colour, depth, clean depth, mask, NOCS). The generator's
frames/s per core is printed as a share of the probe's frames/s (one process): with one worker
that share is the generator's efficiency; with two workers it also shows how well two processes
share the cores.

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

from simdata.generate import GenerateConfig, run  # noqa: E402

PROBE_CATEGORIES = ("bottle", "bowl", "can", "mug", "camera")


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


def ceiling_probe(frames: int) -> float:
    """Frames/s of the probe (see the module docstring) at 640x480 in this process."""
    import cv2
    import pyrender

    from simdata.camera import look_at, opencv_to_opengl

    g, nocs, seg, cam_g, cam_n = _probe_scene()
    osr = pyrender.OffscreenRenderer(640, 480)
    try:
        def frame(i: int) -> None:
            az = 2 * np.pi * i / max(frames, 1)
            eye = np.array([0.8 * np.cos(az), 0.8 * np.sin(az), 0.6])
            pose = opencv_to_opengl(look_at(eye, np.zeros(3)))
            g.set_pose(cam_g, pose)
            nocs.set_pose(cam_n, pose)
            color, _ = osr.render(g, flags=pyrender.RenderFlags.RGBA)
            coord, _ = osr.render(nocs, flags=pyrender.RenderFlags.FLAT)
            labels, depth = osr.render(g, flags=pyrender.RenderFlags.SEG, seg_node_map=seg)
            depth_mm = np.round(depth * 1000).astype(np.uint16)
            for img in (color[..., :3], depth_mm, depth_mm, labels[..., 0], coord[..., :3]):
                ok, _ = cv2.imencode(".png", np.ascontiguousarray(img))
                assert ok

        for i in range(3):  # warm-up: shader compilation, uploads
            frame(i)
        t0 = time.perf_counter()
        for i in range(frames):
            frame(i)
        return frames / (time.perf_counter() - t0)
    finally:
        osr.delete()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--probe-frames", type=int, default=40)
    ap.add_argument("--shadows", action="store_true", help="render shadow maps (off by default)")
    args = ap.parse_args()
    config = GenerateConfig.from_dict({"scene": {"shadows": args.shadows}})
    print(f"{args.scenes} scenes x {args.frames} frames, 640x480, shadows={'on' if args.shadows else 'off'}")
    probe = ceiling_probe(args.probe_frames)
    print(f"ceiling probe (5 objects + table; colour, NOCS and label passes; 5 PNGs; one process): {probe:.2f} frames/s")
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            r = run(d, args.scenes, args.frames, seed=0, split="train", workers=workers, config=config, progress=False)
        b = r["breakdown_s"]
        total = sum(b.values()) or 1.0
        parts = ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in b.items())
        per_core = r["fps"] / workers
        print(f"workers={workers}: {r['frames_written']} frames in {r['wall_s']:.1f} s = {r['fps']:.2f} frames/s "
              f"({per_core:.2f} per core = {100 * per_core / probe:.0f}% of the probe); {parts}")
    print(f"probe again: {ceiling_probe(args.probe_frames):.2f} frames/s (the machine's load can drift during a run)")


if __name__ == "__main__":
    main()
