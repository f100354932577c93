#!/usr/bin/env python
"""Inference speed of SSP-Pose: the direct pose path against the NOCS + Umeyama/RANSAC path.

    python bench/infer_speed.py [--configs D D_cpu tiny] [--batches 1 32] [--repeats 3] [--threads N] [--devices cpu cuda]
        [--profile] [--options] [--search] [--resamples K ...] [--json OUT.json]

Both paths through :meth:`ssp_pose.infer.Predictor.predict_points` (points already sampled, as a
detector + sampler would hand them over), on the same inputs, in one run:

* direct  - config D (``configs/D.yaml``): encoder on the observed points + pose head
  (``SSPPose.forward_pose``), the path SSP-Pose runs at inference;
* umeyama - config A2 (``configs/A2.yaml``): encoder on the points and on the category prior,
  deformation + matching heads (NOCS = softmax(A) (P + D)), then per instance Umeyama + RANSAC
  (``solve_pose_from_nocs``, SPD's post-processing); its network part is also timed alone;
* the same two for ``configs/D_cpu.yaml`` (the shipped model) and ``configs/tiny.yaml`` (with their no-Direct twins).

Random weights (speed does not depend on them), random box-surface clouds at ~1 m, categories
cycling through the six classes. Frames per second = batch / seconds per call (median of
``--repeats`` after one warm-up call). Targets checked: direct >= 2x the Umeyama path, and
>= 30 FPS at batch 1 on this CPU. ``--profile`` prints where the full direct path spends its time
(torch.profiler, grouped: kNN = cdist + topk, gathers, matmuls / 1x1 convs, ...); ``--options``
times speed options that need no model change (thread count, inference_mode vs no_grad, fewer
points at inference). ``--search`` times the rotation search (``ssp_pose.search``, an option of
ours) of one unsure instance at batch 1 beside the plain direct path, for each ``--configs`` entry;
``--resamples 4 8`` the point-resampling ensemble (``ssp_pose.ensemble``, ours too) of one instance
at batch 1: K draws through one forward plus their average, against one draw. ``--refine DATA``
times the whole pose path of the shipped checkpoint per instance, batch 1 (one mask a call), one
thread, without and with the depth refinement (``Predictor(..., refine="icp")``, ``ssp_pose.refine``),
each with and without the rotation search (the Predictor's default: on),
on the first ``--refine-frames`` frames of ``DATA/CAMERA/{--refine-split}`` with their GT masks: the
median wall and CPU (process) seconds per instance of each path (target: refined <= 0.1 s).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from simdata import categories, nocs_io
from simdata.utils.atomic import atomic_write_json
from ssp_pose.config import Config
from ssp_pose.infer import Predictor
from ssp_pose.model import SSPPose

ROOT = Path(__file__).resolve().parents[1]

TARGET_RATIO = 2.0
TARGET_FPS_B1 = 30.0


def no_direct_twin(cfg: Config, name: str) -> Config:
    """``cfg`` as row A2 (no pose head, prior on, no recon head, SPD losses)."""
    d = cfg.to_dict()
    d["name"] = name
    d["model"].update(direct=False, prior=True, sym_recon=False)
    d["loss"].update(sym_loss=False, removal=False)
    return Config.from_dict(d)


def object_clouds(batch: int, n_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(B, N, 3) points on the camera-facing faces of category-mean-size boxes at ~1 m, and the
    class ids (cycling 1..6)."""
    rng = np.random.default_rng(seed)
    ids = np.arange(batch) % categories.NUM_CATEGORIES + 1
    pts = np.empty((batch, n_points, 3), np.float32)
    for b, c in enumerate(ids):
        size = categories.MEAN_SIZES_M[c - 1]
        u = rng.uniform(-0.5, 0.5, size=(n_points, 3)) * size
        face = rng.integers(0, 2, n_points)  # front (z) or top (y) face
        u[face == 0, 2] = -size[2] / 2
        u[face == 1, 1] = -size[1] / 2
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        pts[b] = u @ q.T + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), 1.0])
    return pts, ids


def seconds_per_call(fn, repeats: int, sync) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _sync(device: torch.device):
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


def bench_pair(direct_cfg: Config, nocs_cfg: Config, batches, repeats: int, device: str) -> list[dict]:
    dev = torch.device(device)
    sync = _sync(dev)
    torch.manual_seed(0)
    direct = Predictor.from_model(SSPPose(direct_cfg), direct_cfg, device=dev, rotation_search=False)  # the network alone
    umeyama = Predictor.from_model(SSPPose(nocs_cfg), nocs_cfg, device=dev)
    rows = []
    for b in batches:
        pts, ids = object_clouds(b, direct_cfg.model.n_points)
        pts_t = torch.as_tensor(pts, device=dev)
        reps = repeats if b == 1 else max(1, repeats - 1)
        t_direct = seconds_per_call(lambda: direct.predict_points(pts_t, ids), reps, sync)
        t_umeyama = seconds_per_call(lambda: umeyama.predict_points(pts_t, ids), reps, sync)
        batch = {"points": pts_t, "category": torch.as_tensor(ids - 1, device=dev),
                 "prior": umeyama.prior[torch.as_tensor(ids - 1, device=dev)]}

        def nocs_net():
            with torch.inference_mode():
                umeyama.model(batch)

        t_net = seconds_per_call(nocs_net, reps, sync)
        rows.append({"config": direct_cfg.name, "device": device, "batch": b,
                     "direct_ms": 1000 * t_direct, "umeyama_ms": 1000 * t_umeyama,
                     "umeyama_net_ms": 1000 * t_net, "direct_fps": b / t_direct,
                     "umeyama_fps": b / t_umeyama, "ratio": t_umeyama / t_direct})
        r = rows[-1]
        print(f"{r['config']:>5} {device:>5} batch {b:>3}: direct {r['direct_ms']:9.1f} ms "
              f"({r['direct_fps']:7.1f} FPS) | umeyama {r['umeyama_ms']:9.1f} ms "
              f"({r['umeyama_fps']:7.1f} FPS; network {r['umeyama_net_ms']:.1f} ms) | "
              f"ratio {r['ratio']:.2f}x", flush=True)
    return rows


# --------------------------------------------------------------------------------------------
# Profile and options
# --------------------------------------------------------------------------------------------

_GROUPS = (
    ("kNN (cdist + topk / argmin)", ("cdist", "topk", "argmin", "_euclidean_dist", "sort")),
    ("gathers (index)", ("index", "gather", "take")),
    ("matmul / 1x1 conv", ("mm", "matmul", "bmm", "addmm", "conv", "linear", "baddbmm")),
    ("batch norm", ("batch_norm", "native_batch_norm")),
    ("max / sum reductions", ("max", "sum", "amax")),
    ("elementwise (relu, mul, add, normalize, cat, copy)", ("relu", "mul", "add", "sub", "div", "norm",
                                                             "cat", "clamp", "sigmoid", "pow", "sqrt",
                                                             "expand", "copy", "contiguous", "clone",
                                                             "where", "fill", "zero")),
)


def profile_direct(cfg: Config, n_points: int | None = None, repeats: int = 3) -> dict:
    """torch.profiler of forward_pose at batch 1: self CPU time grouped by op family, and where
    in the model it goes (encoder layers vs pose head)."""
    from torch.profiler import ProfilerActivity, profile, record_function

    torch.manual_seed(0)
    model = SSPPose(cfg).eval()
    n = n_points or cfg.model.n_points
    pts, ids = object_clouds(1, n)
    pts_t, cat = torch.as_tensor(pts), torch.as_tensor(ids - 1)
    enc = model.encoder

    def run():
        with torch.inference_mode():
            with record_function("encoder"):
                mean = pts_t.mean(dim=1)
                centred = pts_t - mean[:, None]
                feat, glob = enc(centred, cat)
            with record_function("pose_head"):
                model.pose_head(feat, glob, centred)

    run()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            run()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    groups = {g: 0.0 for g, _ in _GROUPS}
    groups["other"] = 0.0
    for e in events:
        name = e.key.lower().replace("aten::", "")
        for g, keys in _GROUPS:  # first group with a key in the op name (order matters)
            if any(k in name for k in keys):
                groups[g] += e.self_cpu_time_total
                break
        else:
            if not name.startswith(("encoder", "pose_head")):
                groups["other"] += e.self_cpu_time_total
    scopes = {e.key: e.cpu_time_total / repeats / 1000 for e in events if e.key in ("encoder", "pose_head")}
    print(f"\nprofile: config {cfg.name}, forward_pose, batch 1, {n} points "
          f"({total / repeats / 1000:.1f} ms self CPU per call)")
    for g, v in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"  {g:<48} {100 * v / max(total, 1):5.1f} %")
    for k, v in scopes.items():
        print(f"  scope {k:<42} {v:8.1f} ms")
    print("  top ops by self CPU time:")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:10]:
        print(f"    {e.key:<40} {e.self_cpu_time_total / repeats / 1000:8.2f} ms  x{e.count // repeats}")
    return {"groups_percent": {g: 100 * v / max(total, 1) for g, v in groups.items()},
            "scopes_ms": scopes, "self_cpu_ms": total / repeats / 1000}


def speed_options(cfg: Config, repeats: int) -> list[dict]:
    """Options that need no model change, timed at batch 1 on the CPU."""
    torch.manual_seed(0)
    model = SSPPose(cfg).eval()
    rows = []
    n0 = cfg.model.n_points
    base_threads = torch.get_num_threads()

    def timed(label, fn):
        t = seconds_per_call(fn, repeats, lambda: None)
        rows.append({"option": label, "ms": 1000 * t, "fps": 1 / t})
        print(f"  {label:<52} {1000 * t:8.1f} ms  {1 / t:6.1f} FPS", flush=True)

    print(f"\noptions without model changes: config {cfg.name}, batch 1, CPU")
    pts, ids = object_clouds(1, n0)
    pts_t, cat = torch.as_tensor(pts), torch.as_tensor(ids - 1)
    timed("plain (autograd on)", lambda: model.forward_pose(pts_t, cat))
    with torch.no_grad():
        timed("torch.no_grad", lambda: model.forward_pose(pts_t, cat))
    with torch.inference_mode():
        timed("torch.inference_mode (Predictor)", lambda: model.forward_pose(pts_t, cat))
        for threads in sorted({1, base_threads}):
            torch.set_num_threads(threads)
            timed(f"inference_mode, {threads} thread(s)", lambda: model.forward_pose(pts_t, cat))
        torch.set_num_threads(base_threads)
        for n in (512, 256):
            if n < n0:
                p, c = object_clouds(1, n)
                pt, ct = torch.as_tensor(p), torch.as_tensor(c - 1)
                timed(f"inference_mode, {n} points (accuracy not validated)",
                      lambda pt=pt, ct=ct: model.forward_pose(pt, ct))
    return rows


def search_speed(cfg: Config, repeats: int) -> dict:
    """Batch 1 on the CPU: the direct path, and the direct path plus the rotation search of the
    instance as if its first ``conf_y`` were below the threshold (every instance searched)."""
    from simdata.prior import load_prior, subsample_prior
    from ssp_pose.search import search_uncertain

    torch.manual_seed(0)
    model = SSPPose(cfg).eval()
    prior = torch.as_tensor(subsample_prior(load_prior(), cfg.model.n_prior_points))
    pts, ids = object_clouds(1, cfg.model.n_points)
    pts_t, cat = torch.as_tensor(pts), torch.as_tensor(ids - 1)

    def searched():
        first = model.forward_pose(pts_t, cat)
        first["conf_y"] = torch.zeros_like(first["conf_y"])
        return search_uncertain(model, pts_t, cat, first, prior)

    with torch.inference_mode():
        plain = seconds_per_call(lambda: model.forward_pose(pts_t, cat), repeats, lambda: None)
        search = seconds_per_call(searched, repeats, lambda: None)
    print(f"\nrotation search, config {cfg.name}, batch 1, CPU: direct {1000 * plain:.1f} ms, "
          f"direct + search of an unsure instance {1000 * search:.1f} ms ({search / plain:.1f}x)", flush=True)
    return {"config": cfg.name, "direct_ms": 1000 * plain, "searched_ms": 1000 * search}


def resample_speed(cfg: Config, ks: list[int], repeats: int) -> dict:
    """Batch 1 on the CPU: one instance's K draws through the direct path in one forward and
    their average (:func:`ssp_pose.ensemble.average_draws`), for each K, against one draw (the
    network and the average; drawing K point sets from a mask, which ``predict`` also does, is
    left out)."""
    from ssp_pose.ensemble import average_draws

    torch.manual_seed(0)
    predictor = Predictor(SSPPose(cfg), cfg, rotation_search=False, refine="none")  # the network alone
    row = {"config": cfg.name, "ms": {}}
    n = cfg.model.n_points
    cloud, _ = object_clouds(1, 4 * n)  # one object's pixels; each draw takes n of them
    rng = np.random.default_rng(0)
    for k in sorted({1, *ks}):
        pts = np.stack([cloud[0, rng.choice(4 * n, n, replace=False)] for _ in range(k)])
        ids = np.ones(k, dtype=np.int64)  # one object's draws (the clouds' first class)

        def call(pts=pts, ids=ids, k=k):
            return average_draws(predictor.predict_points(pts, ids), ids[:1], k)

        row["ms"][k] = 1000 * seconds_per_call(call, repeats, lambda: None)
    one = row["ms"][1]
    print(f"\npoint resampling, config {cfg.name}, batch 1, CPU: " +
          ", ".join(f"{k} draws {ms:.1f} ms ({ms / one:.1f}x, {1000 / ms:.1f} FPS)" for k, ms in row["ms"].items()),
          flush=True)
    return row


# --------------------------------------------------------------------------------------------

TARGET_REFINED_S = 0.1


def refine_speed(data: Path, split: str, n_frames: int, repeats: int) -> dict:
    """Median seconds per instance (wall and process CPU) of the shipped pose path at batch 1,
    without and with the refinement, on a dataset split's frames and GT masks."""
    from ssp_pose.data.dataset import load_intrinsics
    from ssp_pose.infer import SHIPPED_CHECKPOINT

    K = load_intrinsics(data, "CAMERA", None)
    frames = []
    for entry in nocs_io.read_list(data / "CAMERA" / f"{split}_list.txt")[:n_frames]:
        prefix = data / "CAMERA" / entry
        label = nocs_io.read_label(f"{prefix}_label.pkl")
        depth, mask = nocs_io.read_depth(f"{prefix}_depth.png"), nocs_io.read_mask(f"{prefix}_mask.png")
        rgb = np.zeros(depth.shape + (3,), np.uint8)
        frames += [(rgb, depth, (mask == i)[None], np.array([c])) for i, c in zip(label["instance_ids"], label["class_ids"])]
    out = {"data": str(data), "split": split, "frames": n_frames, "instances": len(frames)}
    paths = {"none_no_search": ("none", False), "none": ("none", None), "icp_no_search": ("icp", False),
             "icp": ("icp", None)}  # None: the Predictor's default rotation search (on)
    for mode, (refine, search) in paths.items():
        predictor = Predictor.from_checkpoint(SHIPPED_CHECKPOINT, refine=refine, rotation_search=search)
        predictor.predict(*frames[0][:4], K)  # warm-up
        wall, cpu = [], []
        for rgb, depth, masks, ids in frames:
            w, c = [], []
            for _ in range(repeats):
                w0, c0 = time.perf_counter(), time.process_time()
                predictor.predict(rgb, depth, masks, ids, K)
                w.append(time.perf_counter() - w0)
                c.append(time.process_time() - c0)
            wall.append(min(w))
            cpu.append(min(c))
        out[mode] = {"median_wall_s": statistics.median(wall), "median_cpu_s": statistics.median(cpu),
                     "mean_wall_s": statistics.fmean(wall), "mean_cpu_s": statistics.fmean(cpu)}
        print(f"pose path, refine {refine}, rotation search {'on' if predictor.rotation_search else 'off'}: "
              f"{out[mode]['median_wall_s'] * 1000:.1f} ms wall, {out[mode]['median_cpu_s'] * 1000:.1f} ms CPU "
              f"per instance (median of {len(frames)}; mean {out[mode]['mean_wall_s'] * 1000:.1f} wall, "
              f"{out[mode]['mean_cpu_s'] * 1000:.1f} CPU; batch 1, {torch.get_num_threads()} thread(s))", flush=True)
    for clock in ("wall", "cpu"):  # on a shared machine wall time is CPU time times the load
        v = out["icp"][f"median_{clock}_s"]
        print(f"  refined path {v:.3f} s/instance {clock} (target <= {TARGET_REFINED_S} s): "
              f"{'met' if v <= TARGET_REFINED_S else 'NOT met'}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (median)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when present")
    ap.add_argument("--configs", nargs="+", default=["D", "D_cpu", "tiny"], choices=["D", "D_cpu", "tiny"],
                    help="D: paper widths; D_cpu: the shipped model's; tiny: tests'")
    ap.add_argument("--profile", action="store_true", help="profile the full direct path at batch 1")
    ap.add_argument("--options", action="store_true", help="time speed options of the full direct path")
    ap.add_argument("--search", action="store_true",
                    help="time the rotation search of an unsure instance (ssp_pose.search)")
    ap.add_argument("--resamples", type=int, nargs="+", default=None, metavar="K",
                    help="time the point-resampling ensemble of one instance at K draws (ssp_pose.ensemble)")
    ap.add_argument("--refine", type=Path, default=None, metavar="DATA",
                    help="time the pose path with and without the depth refinement on this dataset's frames")
    ap.add_argument("--refine-split", default="val")
    ap.add_argument("--refine-frames", type=int, default=10)
    ap.add_argument("--json", default=None, help="also write the figures as JSON here")
    args = ap.parse_args(argv)
    if args.repeats < 1 or any(b < 1 for b in args.batches) or any(k < 1 for k in args.resamples or []):
        print("error: --repeats, --batches and --resamples must be positive", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, devices {devices}", flush=True)
    pairs = {"D": (Config.from_yaml(ROOT / "configs" / "D.yaml"), Config.from_yaml(ROOT / "configs" / "A2.yaml"))}
    tiny = Config.from_yaml(ROOT / "configs" / "tiny.yaml")
    pairs["tiny"] = (tiny, no_direct_twin(tiny, "tiny-A2"))
    shipped = Config.from_yaml(ROOT / "configs" / "D_cpu.yaml")
    pairs["D_cpu"] = (shipped, no_direct_twin(shipped, "D_cpu-A2"))
    report: dict = {"torch": torch.__version__, "threads": torch.get_num_threads(), "rows": []}
    for device in devices:
        for name in args.configs:
            report["rows"] += bench_pair(*pairs[name], args.batches, args.repeats, device)
    print("\ntargets:")
    ok = True
    for r in report["rows"]:
        if r["config"] not in ("D", "D_cpu"):
            continue
        checks = [f"direct/umeyama {r['ratio']:.2f}x (target >= {TARGET_RATIO:.0f}x): "
                  f"{'met' if r['ratio'] >= TARGET_RATIO else 'NOT met'}"]
        if r["batch"] == 1 and r["device"] == "cpu":
            checks.append(f"{r['direct_fps']:.1f} FPS at batch 1 (target >= {TARGET_FPS_B1:.0f}): "
                          f"{'met' if r['direct_fps'] >= TARGET_FPS_B1 else 'NOT met'}")
            ok &= r["direct_fps"] >= TARGET_FPS_B1
        ok &= r["ratio"] >= TARGET_RATIO
        print(f"  D {r['device']} batch {r['batch']}: " + "; ".join(checks))
    report["targets_met"] = bool(ok)
    if args.profile:
        report["profile"] = profile_direct(pairs["D"][0])
    if args.options:
        report["options"] = speed_options(pairs["D"][0], args.repeats)
    if args.search:
        report["search"] = [search_speed(pairs[name][0], args.repeats) for name in args.configs]
    if args.resamples:
        report["resamples"] = [resample_speed(pairs[name][0], args.resamples, args.repeats) for name in args.configs]
    if args.refine:
        report["refine"] = refine_speed(args.refine, args.refine_split, args.refine_frames, args.repeats)
    if args.json:
        atomic_write_json(args.json, report, indent=1)
    # A benchmark reports; it does not fail the build on a slow or busy machine.
    return 0


if __name__ == "__main__":
    sys.exit(main())
