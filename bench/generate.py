#!/usr/bin/env python
"""Scene-generation speed: frames per second with one worker on one core and two workers, the
scaling (two workers / one), the two workers' end-to-end frames/s as a share of a one-core
rendering-ceiling probe, the time per stage, and what textures and the room cost per rendered
frame, all measured in one run.

    python bench/generate.py [--scenes 8] [--frames 10] [--probe-frames 40] [--render-scenes 4]

The ceiling probe is what rasterisation plus encoding alone costs on one core: a fixed scene of
five objects and a table (no physics, no noise, no textures, meshes uploaded once), llvmpipe held
to one thread (``LP_NUM_THREADS=1``), and per frame a lit colour pass, a flat NOCS pass (NOCS
coordinates as vertex colours), a segmentation pass and five PNGs encoded with OpenCV's defaults.
It runs in this process before and after the generator runs (their mean is the reference).

One worker runs in a child process pinned to one core (``sched_setaffinity``; its thread caps
follow: :func:`simdata.threads.worker_share`), two workers in a child process free to use the
machine; both are timed end to end (interpreter start, imports, GL contexts and shape generation
included) and by ``simdata.generate.run``'s own clock. The render-cost section renders the frames
of ``--render-scenes`` scenes in turns three ways in this process and reports the CPU time each
took: flat per-face colours and no room (the look before textures), textured, and textured with
the room.

The machine may be shared: absolute numbers drift with its load, and where other sessions keep
the cores busy the scheduler (Linux autogroups) gives this session its share whatever the number
of its processes, so wall-clock scaling says little there. The CPU time a frame costs (the child
processes' user + system time, the probe's process time) does not depend on the load: the bench
prints the scaling and the probe share that the two figures give on free cores as well.
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ["LP_NUM_THREADS"] = "1"  # the probe's llvmpipe: one core (read when its context is made)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from simdata.generate import MAX_FRAMES_PER_SCENE, GenerateConfig  # noqa: E402
from simdata.threads import THREAD_ENV  # noqa: E402
from simdata.utils.checks import check_integer  # noqa: E402
from simdata.utils.cli import OneLineParser  # noqa: E402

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


def ceiling_probe(frames: int) -> tuple[float, float]:
    """(frames/s, CPU seconds per frame) of the probe at 640x480 in this process."""
    probe = CeilingProbe()
    try:
        cpu = time.process_time()
        fps = frames / probe.run(frames)
        return fps, (time.process_time() - cpu) / frames
    finally:
        probe.close()


_CHILD = """
import json, sys, tempfile
from simdata.generate import GenerateConfig, run
scenes, frames, workers = (int(a) for a in sys.argv[1:4])
with tempfile.TemporaryDirectory() as d:
    r = run(d, scenes, frames, seed=0, split="train", workers=workers, config=GenerateConfig(), progress=False)
print(json.dumps({k: r[k] for k in ("frames_written", "wall_s", "fps", "breakdown_s")}))
"""


def generator_run(scenes: int, frames: int, workers: int, cores: set[int] | None) -> dict:
    """``simdata.generate.run`` in a fresh process (pinned to ``cores`` if given): its own
    figures plus ``e2e_s``, the process's wall time, and ``cpu_s``, the CPU time of the process
    and its workers (user + system)."""
    import resource

    def children_cpu() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH")]))
    cpu0, t0 = children_cpu(), time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(scenes), str(frames), str(workers)], env=env,
                          capture_output=True, text=True, preexec_fn=(lambda: os.sched_setaffinity(0, cores)) if cores else None)
    e2e, cpu = time.perf_counter() - t0, children_cpu() - cpu0
    if proc.returncode != 0:
        raise SystemExit(f"generate.py: the generator run failed: {proc.stderr.strip().splitlines()[-1:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["e2e_s"], out["cpu_s"] = e2e, cpu
    return out


def render_cost(scenes: int, frames: int) -> dict[str, float]:
    """CPU seconds per rendered frame (``Renderer.render``, this process's CPU time: the calling
    thread and llvmpipe's) of the same scenes and cameras, in turns: ``flat`` (per-face colours,
    no room), ``textured`` (no room), ``room`` (textured + room)."""
    from simdata.render import Renderer
    from simdata.scene import SceneConfig, sample_camera_poses, sample_scene

    config = SceneConfig()
    names = ("flat", "textured", "room")
    # one renderer per variant: each keeps its scene graph (a renderer rebuilds it when the scene changes)
    renderers = {name: Renderer(config.image_width, config.image_height, config.K) for name in names}
    total = dict.fromkeys(names, 0.0)
    cache: dict = {}
    try:
        for i in range(scenes):
            scene = sample_scene(np.random.default_rng([0, i]), "train", config, shape_cache=cache)
            flat = dataclasses.replace(scene, room=None, objects=[
                dataclasses.replace(o, shape=dataclasses.replace(o.shape, textured=False)) for o in scene.objects])
            variants = {"flat": flat, "textured": dataclasses.replace(scene, room=None), "room": scene}
            cams = sample_camera_poses(np.random.default_rng([1, i]), scene, frames, config)
            for name, sc in variants.items():
                renderers[name].render(sc, cams[0])  # build the scene graph and upload outside the clock
            for cam in cams:
                for name, sc in variants.items():
                    t0 = time.process_time()
                    renderers[name].render(sc, cam)
                    total[name] += time.process_time() - t0
    finally:
        for r in renderers.values():
            r.close()
    return {k: v / (scenes * frames) for k, v in total.items()}


def _stages(b: dict) -> str:
    total = sum(b.values()) or 1.0
    return ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in b.items())


def main() -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       error_prefix="generate.py: ")
    ap.add_argument("--scenes", type=int, default=8, help=">= 1")
    ap.add_argument("--frames", type=int, default=10, help=f"frames a scene, 1..{MAX_FRAMES_PER_SCENE}")
    ap.add_argument("--probe-frames", type=int, default=40, help=">= 1")
    ap.add_argument("--render-scenes", type=int, default=4, help="scenes of the render-cost section, >= 1")
    args = ap.parse_args()
    try:
        for name, v, hi in (("--scenes", args.scenes, None), ("--frames", args.frames, MAX_FRAMES_PER_SCENE),
                            ("--probe-frames", args.probe_frames, None), ("--render-scenes", args.render_scenes, None)):
            check_integer(v, name, 1, hi)
    except ValueError as e:
        ap.error(str(e))
    import cv2

    cv2.setNumThreads(1)
    cores = sorted(os.sched_getaffinity(0))
    print(f"{args.scenes} scenes x {args.frames} frames, 640x480, default config (textures, room); "
          f"{len(cores)} cores; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    (before, cpu_before) = ceiling_probe(args.probe_frames)
    one = generator_run(args.scenes, args.frames, 1, {cores[0]})
    two = generator_run(args.scenes, args.frames, 2, None)
    (after, cpu_after) = ceiling_probe(args.probe_frames)
    probe, probe_cpu = (before + after) / 2, (cpu_before + cpu_after) / 2
    for name, r in (("workers=1 (one core)", one), ("workers=2", two)):
        print(f"{name}: {r['frames_written']} frames, run {r['wall_s']:.1f} s = {r['fps']:.2f} frames/s, end to end "
              f"{r['e2e_s']:.1f} s = {r['frames_written'] / r['e2e_s']:.2f} frames/s, CPU {r['cpu_s']:.1f} s = "
              f"{1000 * r['cpu_s'] / r['frames_written']:.0f} ms a frame; {_stages(r['breakdown_s'])}")
    e2e_two = two["frames_written"] / two["e2e_s"]
    print(f"one-core ceiling probe: {before:.2f} frames/s before, {after:.2f} after (mean {probe:.2f}); "
          f"CPU {1000 * probe_cpu:.0f} ms a frame")
    print(f"scaling, two workers / one: {two['fps'] / one['fps']:.2f}x (run clock), "
          f"{e2e_two / (one['frames_written'] / one['e2e_s']):.2f}x (end to end)")
    print(f"probe share: two workers end to end = {e2e_two / probe:.2f} x the one-core probe "
          f"(run clock: {two['fps'] / probe:.2f} x)")
    # On a loaded machine the wall clock measures the scheduler (Linux autogroups share the CPU
    # per session, not per process): CPU time per frame is what two free cores would divide.
    cpu_one, cpu_two = (r["cpu_s"] / r["frames_written"] for r in (one, two))
    print(f"by CPU time (load-independent): two workers use {cpu_two / cpu_one:.2f} x one worker's CPU a frame "
          f"(on two free cores: {2 * cpu_one / cpu_two:.2f}x the frames/s); two workers end to end on two free "
          f"cores = {2 * probe_cpu / cpu_two:.2f} x the one-core probe")
    cost = render_cost(args.render_scenes, args.frames)
    print(f"render CPU per frame (this process, llvmpipe one thread, {args.render_scenes} scenes x {args.frames} "
          f"frames in turns): flat {1000 * cost['flat']:.0f} ms, textured {1000 * cost['textured']:.0f} ms "
          f"({100 * (cost['textured'] / cost['flat'] - 1):+.0f}%), textured + room {1000 * cost['room']:.0f} ms "
          f"({100 * (cost['room'] / cost['flat'] - 1):+.0f}%)")


if __name__ == "__main__":
    main()
