#!/usr/bin/env python
"""Training and inference speed of SSP-Pose (default: the full config, configs/D.yaml).

    python bench/train_speed.py [--config configs/D.yaml] [--data DIR] [--batch B] [--steps N]
                                [--threads T] [--rounds R] [--device cpu|cuda|all] [--baseline DIR|REV|none]
                                [--bf16]

Measures, on every device asked for (CPU always; CUDA when torch.cuda.is_available()):

* training throughput: samples / s of full optimiser steps (forward of every head, all loss terms,
  backward, gradient clipping, Ranger step) on a batch of real samples of our generated data,
  after one warm-up step; peak memory (CPU: the process's max RSS; CUDA: max allocated);
* data throughput: samples / s of ``PoseDataset.__getitem__`` with augmentation, one process
  (the DataLoader's workers multiply it);
* inference: wall time of ``SSPPose.forward_pose`` (encoder + pose head, eval, no grad) at batch
  1 and 32, median over repeats.

The training step is also timed with a baseline tree (default: commit ``BASELINE_COMMIT``, exported
from this clone's git history into a temporary folder) on the same batch, the two trees alternating
in fresh processes (``--rounds``), and the ratio of their medians is printed: the figure survives a
machine shared with other jobs, since both sides see the same load. ``--baseline`` names another
tree (a folder: a checkout, e.g. ``git worktree add ../base <commit>``) or revision (exported the
same way), or ``none``; when the default commit is not in the clone (a shallow clone, no git) the
ratio is skipped with a note.

``--bf16`` times training steps under bfloat16 autocast (``train.precision: bf16``,
:func:`ssp_pose.engine.autocast_forward`) against float32 eager steps of the same tree, in this
process, on the same batch and initial weights, alternating ``--rounds`` rounds, and prints both
rates and their ratio.

Without --data a small dataset is generated into a temporary folder first (3 scenes x 2 frames,
320 x 240). On CPU the default training batch is 8, not the config's 32 (a batch-32 step of the
full model needs several GB and tens of seconds on a laptop CPU): pass --batch 32 to measure it.
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ssp_pose.data.dataset import AugmentConfig, PoseDataset, collate  # noqa: E402
from ssp_pose.config import LossConfig, ModelConfig  # noqa: E402
from ssp_pose.engine import autocast_forward  # noqa: E402
from ssp_pose.losses import ssp_pose_loss  # noqa: E402
from ssp_pose.model import SSPPose  # noqa: E402
from ssp_pose.train import build_optimizer, load_config, subsample_prior  # noqa: E402
from simdata.prior import load_prior  # noqa: E402

#: The default baseline: the tree before the loss fixes and the training-step rewrites.
BASELINE_COMMIT = "6142205dd1be7b7378516b637a107fd346283009"


def generate(root: Path) -> None:
    cfg = root.parent / "gen.yaml"
    cfg.write_text("scene: {image_width: 320, image_height: 240, intrinsics: [288.75, 288.75, 159.5, 119.5]}\n")
    subprocess.run([sys.executable, str(REPO / "scripts" / "generate_scenes.py"), "--out", str(root),
                    "--num-scenes", "3", "--frames-per-scene", "2", "--seed", "0", "--split", "train",
                    "--config", str(cfg), "--quiet"], check=True, stdout=subprocess.DEVNULL)


def batch_of(ds: PoseDataset, b: int) -> dict:
    return collate([ds[i % len(ds)] for i in range(b)])


def to(batch: dict, device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def export_revision(rev: str, dest: Path, repo: Path = REPO) -> Path:
    """The tree of git revision ``rev`` of ``repo`` written under ``dest`` (``git archive``).

    Raises ValueError (with git's message) when ``repo`` is not a git clone holding ``rev``, or the
    revision's tree is not this project's (no ``ssp_pose/model.py``)."""
    try:
        out = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", rev], capture_output=True)
    except FileNotFoundError:
        raise ValueError("git is not installed") from None
    if out.returncode != 0:
        msg = out.stderr.decode(errors="replace").strip().splitlines()
        raise ValueError(f"revision {rev!r} not in {repo}: {msg[-1] if msg else 'git archive failed'}")
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(out.stdout)) as tar:
        tar.extractall(dest, filter="data")
    if not (dest / "ssp_pose" / "model.py").is_file():
        raise ValueError(f"revision {rev!r}: not a tree of this repository (no ssp_pose/model.py)")
    return dest


def resolve_baseline(arg: str | None, tmp: Path) -> tuple[Path | None, str]:
    """The baseline tree for ``--baseline`` ``arg`` and how to name it in the output.

    ``None`` (the default): :data:`BASELINE_COMMIT` exported under ``tmp``, or no baseline (with
    the reason) when this clone does not hold it; ``"none"``: no baseline; an existing folder: that
    checkout; anything else: a git revision, exported. Raises ValueError for a folder that is not
    a checkout of this repository or a revision that cannot be exported."""
    if arg is not None and arg.lower() == "none":
        return None, "--baseline none"
    if arg is None:
        name = f"the baseline commit ({BASELINE_COMMIT[:7]})"
        try:
            return export_revision(BASELINE_COMMIT, tmp / "baseline"), name
        except ValueError as e:
            return None, f"{name} is not available: {e}"
    path = Path(arg)
    if path.is_dir():
        if not (path / "ssp_pose" / "model.py").is_file():
            raise ValueError(f"--baseline {arg}: not a checkout of this repository (no ssp_pose/model.py)")
        return path.resolve(), str(path)
    return export_revision(arg, tmp / "baseline"), f"revision {arg}"


def bench_train(cfg, batch: dict, device, steps: int) -> tuple[float, float]:
    torch.manual_seed(0)
    model = SSPPose(cfg).to(device).train()
    opt = build_optimizer(model, cfg.train)
    batch = to(batch, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def step():
        out = model(batch)
        loss = ssp_pose_loss(out, batch, cfg)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()

    step()  # warm-up (allocations, kernels)
    sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        step()
    sync(device)
    dt = time.perf_counter() - t
    b = batch["points"].shape[0]
    if device.type == "cuda":
        mem_gb = torch.cuda.max_memory_allocated(device) / 2**30
    else:
        mem_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return steps * b / dt, mem_gb


# Times training steps with whatever ssp_pose is first on sys.path (the tree under test or the
# baseline checkout); argv: config json, batch file, steps, threads. Prints samples/s. A key that
# tree's config does not know (a switch added since) is dropped when it holds the current tree's
# default (``_defaults``: the same network without the switch) and refused otherwise.
_STEP_WORKER = r"""
import dataclasses, json, sys, time, torch
cfg_d, batch_path, steps, threads = json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
from ssp_pose import config as config_module
from ssp_pose.config import Config
defaults = cfg_d.pop("_defaults")
for section, cls in (("model", "ModelConfig"), ("loss", "LossConfig"), ("train", "TrainConfig")):
    known = {f.name for f in dataclasses.fields(getattr(config_module, cls))}
    for key in [k for k in cfg_d[section] if k not in known]:
        value = cfg_d[section].pop(key)
        if value != defaults[section].get(key):
            sys.exit(f"this tree has no {section}.{key}, and the config sets it to {value!r} (not its default)")
from ssp_pose.losses import ssp_pose_loss
from ssp_pose.model import SSPPose
from ssp_pose.train import build_optimizer
cfg = Config.from_dict(cfg_d)
batch = torch.load(batch_path, weights_only=False)
torch.manual_seed(0)
model = SSPPose(cfg).train()
opt = build_optimizer(model, cfg.train)
def step():
    loss = ssp_pose_loss(model(batch), batch, cfg)["total"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
step()
t = time.perf_counter()
for _ in range(steps):
    step()
print(steps * batch["points"].shape[0] / (time.perf_counter() - t))
"""


def _timed_steps(step, steps: int, device) -> float:
    sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        step()
    sync(device)
    return time.perf_counter() - t


def bench_bf16(cfg, batch: dict, device, steps: int, rounds: int) -> str:
    """Training samples/s under bf16 autocast against float32 eager steps (medians over
    ``rounds`` alternating rounds of ``steps`` steps, the same batch and initial weights, each
    side with its own model and optimiser), as one line."""
    batch = to(batch, device)
    b = batch["points"].shape[0]

    def stepper(precision: str):
        torch.manual_seed(0)
        model = SSPPose(cfg).to(device).train()
        opt = build_optimizer(model, cfg.train)

        def step():
            loss = ssp_pose_loss(autocast_forward(model, batch, precision), batch, cfg)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
        return step

    fp32, bf16 = stepper("fp32"), stepper("bf16")
    fp32()  # warm-up
    bf16()
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for _ in range(rounds):
        times["fp32"].append(_timed_steps(fp32, steps, device))
        times["bf16"].append(_timed_steps(bf16, steps, device))
    sps = {k: steps * b / statistics.median(v) for k, v in times.items()}
    return (f"bf16  : {sps['bf16']:8.2f} samples/s bf16 autocast vs {sps['fp32']:8.2f} fp32 eager: "
            f"{sps['bf16'] / sps['fp32']:.2f}x (median of {rounds} alternating rounds of {steps} steps, "
            f"batch {b}, config {cfg.name})")


def bench_against_baseline(cfg, batch: dict, baseline: Path, steps: int, rounds: int,
                           threads: int) -> tuple[float, float]:
    """Median training samples/s of this tree and of ``baseline`` on ``batch``, alternating."""
    # Only what both trees understand: the network and loss switches, the optimiser (a switch the
    # baseline lacks is dropped there when it is at its default here).
    d = cfg.to_dict()
    cfg_d = {"name": d["name"], "model": d["model"], "loss": d["loss"],
             "train": {k: d["train"][k] for k in ("batch_size", "lr", "optimizer")},
             "_defaults": {"model": dataclasses.asdict(ModelConfig()), "loss": dataclasses.asdict(LossConfig()),
                           "train": {}}}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "batch.pt"
        torch.save({k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}, path)
        speeds: dict[str, list[float]] = {"current": [], "baseline": []}
        for _ in range(rounds):
            for name, tree in (("baseline", baseline), ("current", REPO)):
                env = dict(os.environ, PYTHONPATH=str(tree))
                out = subprocess.run([sys.executable, "-c", _STEP_WORKER, json.dumps(cfg_d), str(path),
                                      str(steps), str(threads)], env=env, cwd=str(tree),
                                     capture_output=True, text=True)
                if out.returncode != 0:
                    raise SystemExit(f"training step with the {name} tree ({tree}) failed:\n{out.stderr[-2000:]}")
                speeds[name].append(float(out.stdout.strip().splitlines()[-1]))
    return statistics.median(speeds["current"]), statistics.median(speeds["baseline"])


def bench_infer(cfg, ds: PoseDataset, device, repeats: int) -> dict[int, float]:
    torch.manual_seed(0)
    model = SSPPose(cfg).to(device).eval()
    out = {}
    for b in (1, 32):
        batch = to(batch_of(ds, b), device)
        times = []
        with torch.no_grad():
            model.forward_pose(batch["points"], batch["category"])
            for _ in range(repeats):
                sync(device)
                t = time.perf_counter()
                model.forward_pose(batch["points"], batch["category"])
                sync(device)
                times.append(time.perf_counter() - t)
        out[b] = statistics.median(times) * 1e3
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "D.yaml"))
    ap.add_argument("--data", default=None, help="dataset root (default: generate a small one)")
    ap.add_argument("--batch", type=int, default=None, help="training batch (default: 8 on CPU, config's on CUDA)")
    ap.add_argument("--steps", type=int, default=2, help="timed training steps (CPU; CUDA uses 5x)")
    ap.add_argument("--repeats", type=int, default=3, help="timed forward_pose calls per batch size")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"])
    ap.add_argument("--baseline", default=None, metavar="DIR|REV|none",
                    help="the tree to time the training step against, printing the ratio: a checkout "
                         f"folder, a git revision, or none (default: the baseline commit, "
                         f"{BASELINE_COMMIT[:7]})")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds with --baseline and --bf16")
    ap.add_argument("--bf16", action="store_true",
                    help="also time bf16 autocast training steps against fp32 eager ones (the ratio)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            baseline, baseline_name = resolve_baseline(args.baseline, Path(tmp))
        except ValueError as e:
            ap.error(str(e))
        root = Path(args.data) if args.data else Path(tmp) / "data"
        if not args.data:
            print(f"generating a small dataset in {root} ...", flush=True)
            generate(root)
        prior = subsample_prior(load_prior(), cfg.model.n_prior_points)
        ds = PoseDataset(root, n_points=cfg.model.n_points, prior=prior)
        aug = PoseDataset(root, n_points=cfg.model.n_points, prior=prior, augment=AugmentConfig())
        n = 64
        t = time.perf_counter()
        for i in range(n):
            aug[i % len(aug)]
        print(f"config {cfg.name}: {cfg.model.n_points} points, prior {cfg.model.n_prior_points}; "
              f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
        data_rate = n / (time.perf_counter() - t)
        print(f"data  : {data_rate:8.1f} samples/s  (PoseDataset with augmentation, "
              f"1 process, {len(ds)} instances in {root})")
        devices = []
        if args.device in ("cpu", "all"):
            devices.append(torch.device("cpu"))
        if args.device in ("cuda", "all") and torch.cuda.is_available():
            devices.append(torch.device("cuda"))
        elif args.device == "cuda":
            print("cuda  : not available")
        for dev in devices:
            name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
            b = args.batch or (cfg.train.batch_size if dev.type == "cuda" else 8)
            steps = args.steps * (5 if dev.type == "cuda" else 1)
            sps, mem = bench_train(cfg, batch_of(ds, b), dev, steps)
            mem_name = "max allocated" if dev.type == "cuda" else "process max RSS"
            print(f"train : {sps:8.2f} samples/s  {name}, batch {b}, {steps} steps; {mem_name} {mem:.2f} GiB")
            if baseline is None and dev.type == "cpu":
                print(f"step  : no ratio ({baseline_name})")
            elif dev.type == "cpu":
                cur, base = bench_against_baseline(cfg, batch_of(ds, b), baseline, steps,
                                                   args.rounds, torch.get_num_threads())
                print(f"step  : {cur:8.2f} samples/s this tree vs {base:8.2f} baseline "
                      f"({baseline_name}): {cur / base:.2f}x (median of {args.rounds} alternating rounds, "
                      f"batch {b})")
                # The baseline loaded data in the training process (num_workers 0: data time adds to
                # the step); this tree's configs load it in a worker process beside the step.
                serial = 1.0 / (1.0 / base + 1.0 / data_rate)
                overlapped = min(cur, data_rate * max(cfg.train.num_workers, 1)) if cfg.train.num_workers else \
                    1.0 / (1.0 / cur + 1.0 / data_rate)
                print(f"loop  : {overlapped:8.2f} samples/s this tree ({cfg.train.num_workers} loader worker(s)) vs "
                      f"{serial:8.2f} baseline (data in the training process): {overlapped / serial:.2f}x "
                      f"(from the step and data rates above; spare cores assumed for the workers)")
            if args.bf16:
                print(bench_bf16(cfg, batch_of(ds, b), dev, steps, args.rounds), flush=True)
            inf = bench_infer(cfg, ds, dev, args.repeats)
            print(f"infer : forward_pose {inf[1]:8.1f} ms at batch 1, {inf[32]:8.1f} ms at batch 32 "
                  f"({32e3 / inf[32]:.0f} instances/s)  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
