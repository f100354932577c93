#!/usr/bin/env python
"""Package a trained run as the shipped checkpoint, with its model card.

    python scripts/ship_model.py --run RUN_DIR --data DATA_ROOT --eval EVAL_DIR [--out ssp_pose/checkpoints]
        [--previous-eval EVAL_DIR]

Writes ``ssp_pose_d_cpu.pt`` (``{"config", "model", "step", "history", ...}``, weights in fp16 to stay
small; ``Predictor.from_checkpoint`` casts them back to fp32), ``MODEL_CARD.md`` and, when the run
has one, ``curves.png`` (loss and validation metrics against steps). The card lists config,
training data (frames, object observations, distinct training shapes, seed), every stage of a
warm-restart chain (steps, samples, hours), hardware, and the NOCS metrics measured by
``scripts/eval.py`` on the held-out test split (unseen instances), beside the previous model's on
the same split when ``--previous-eval`` is given.

A chain is followed through ``run.json``'s ``init``: a run folder, or a shipped checkpoint whose
``history`` (written here) lists the stages before it.

``--checkpoint FILE`` ships FILE's weights instead of ``RUN/final.pt`` (e.g. ``RUN/final_ema.pt``).
Without ``--run``, FILE must carry a ``history`` (a shipped checkpoint): the card's stages are that history and its training data the
``training_data`` record written here, or, for a file shipped before that record existed,
counted from ``--data`` over the first ``--instances`` observations of the train split (the
last stage's ``run.json`` "instances") or its first ``--frames`` frames.

    python scripts/eval.py --checkpoint ssp_pose/checkpoints/ssp_pose_d_cpu.pt --data DATA --split test --out EVAL
    python scripts/ship_model.py --checkpoint ssp_pose/checkpoints/ssp_pose_d_cpu.pt --data DATA --eval EVAL
"""
from __future__ import annotations

import argparse
import io
import json
import os
import platform
import sys
from pathlib import Path

import torch

from simdata import nocs_io
from simdata.utils.atomic import atomic_save, atomic_write_text
from simdata.utils.cli import OneLineParser, fail
from ssp_pose.checkpoint import half_weights, weights_only_reason

METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")



def folder_names(paths):
    """The data roots of a run as their folder names: a card and a checkpoint name no machine's paths."""
    if paths is None:
        return None
    return [Path(p).name for p in ([paths] if isinstance(paths, str) else paths)]

def training_data_stats(root: Path, split: str = "train", instances: int | None = None,
                        max_frames: int | None = None) -> dict:
    """Frames, labelled object observations and distinct shapes of a generated split.

    ``instances``: the count the run recorded (``run.json``); a split that has grown since (a
    generation still running when training started) is counted only up to the frames that
    held them, its list being in generation order. ``max_frames``: count the first N frames."""
    frames, observations, models = 0, 0, set()
    for entry in nocs_io.read_list(root / "CAMERA" / f"{split}_list.txt"):
        if instances is not None and observations >= instances:
            break
        if max_frames is not None and frames >= max_frames:
            break
        label = nocs_io.read_label(root / "CAMERA" / f"{entry}_label.pkl")
        frames += 1
        observations += len(label["class_ids"])
        models.update(label["model_list"])
    meta = json.loads((root / "meta.json").read_text())
    return {"frames": frames, "observations": observations, "distinct_shapes": len(models),
            "seed": meta["splits"][split]["seed"], "code_version": meta.get("code_version")}


def training_wall_s(log_csv: Path, batch_size: int) -> float:
    """Training time summed from log.csv (each row: steps since the last row / samples per second)."""
    import csv

    total, last = 0.0, 0
    with open(log_csv) as f:
        for row in csv.DictReader(f):
            step = int(row["step"])
            total += (step - last) * batch_size / max(float(row["samples_per_s"]), 1e-9)
            last = step
    return total


def run_chain(run: Path) -> tuple[list[Path], list[dict]]:
    """The run and, for a warm restart (``run.json`` "init"), the runs it started from, oldest
    first; plus the ``history`` of a shipped checkpoint at the chain's start (else [])."""
    chain = [run]
    while True:
        init = json.loads((chain[-1] / "run.json").read_text()).get("init")
        if not init:
            return chain[::-1], []
        parent = Path(init).parent
        if not (parent / "run.json").exists() or not (parent / "log.csv").exists():
            history = []
            if Path(init).is_file():
                history = read_checkpoint(Path(init), f"{chain[-1] / 'run.json'}: its --init").get("history") or []
            if not history:
                raise ValueError(f"{chain[-1] / 'run.json'}: its --init {init} is neither in a run folder "
                                 f"with run.json and log.csv nor a shipped checkpoint with a history")
            # Shipping into the file the chain started from overwrites it with this chain's stages:
            # a second shipping of the same chain reads them back; they are counted once.
            names = {r.name for r in chain}
            cut = next((k for k, h in enumerate(history) if h.get("run") in names), len(history))
            return chain[::-1], list(history[:cut])
        if parent in chain:
            raise ValueError(f"{chain[-1] / 'run.json'}: --init chain loops at {parent}")
        chain.append(parent)


def read_metrics(folder: Path, flag: str, keys=("data", "split", "n_images", "n_gt", "mean", "per_class")) -> dict:
    """``folder/metrics.json`` as ``scripts/eval.py --data ...`` writes it; ValueError naming
    ``flag`` and the file when it is missing, unreadable or lacks what the card reports."""
    path = Path(folder) / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{flag} {folder}: {path} is missing (the folder of a scripts/eval.py run)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{flag} {folder}: {path} is unreadable ({e})") from None
    if not isinstance(metrics, dict):
        raise ValueError(f"{flag} {folder}: {path} is not a JSON object (a {type(metrics).__name__})")
    missing = [k for k in keys if k not in metrics]
    if missing:
        raise ValueError(f"{flag} {folder}: {path} has no {', '.join(missing)} (write it with "
                         f"scripts/eval.py --data DATA --split test, not --results)")
    check_metrics(metrics, flag, path, full="data" in keys)
    return metrics


def read_checkpoint(path: Path, what: str) -> dict:
    """A checkpoint of scripts/train.py read with ``torch.load(weights_only=True)`` (no code runs);
    ValueError naming ``what`` and the file when it is unreadable, refused or not one."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # whatever a broken or hostile file raises: one line naming it
        raise ValueError(f"{what} {path}: not a checkpoint of scripts/train.py loadable with weights_only=True "
                         f"({type(e).__name__}: {weights_only_reason(e)})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"{what} {path}: not a checkpoint of scripts/train.py (no 'model' and 'config' entries)")
    return ckpt


def check_metrics(metrics: dict, flag: str, path: Path, full: bool = True) -> None:
    """What the card reads of an eval.py ``metrics.json``, checked before anything is written:
    ``mean`` and each ``per_class`` row (a dict, or ``"absent"`` / null for a class without objects) with a number for
    every metric; with ``full`` also ``data`` (a folder), ``split``, ``n_images`` and ``n_gt``."""
    def numbers(row, where):
        bad = [m for m in METRICS if not isinstance(row.get(m), (int, float)) or isinstance(row.get(m), bool)]
        if bad:
            raise ValueError(f"{flag} {path}: {where} has no number for {', '.join(bad)}")
    if not isinstance(metrics.get("mean"), dict):
        raise ValueError(f"{flag} {path}: 'mean' is not an object of metrics")
    numbers(metrics["mean"], "'mean'")
    if not isinstance(metrics.get("per_class"), dict):
        raise ValueError(f"{flag} {path}: 'per_class' is not an object of classes")
    for name, row in metrics["per_class"].items():
        if row is not None and row != "absent":  # a class without objects in the split
            if not isinstance(row, dict):
                raise ValueError(f"{flag} {path}: per_class {name!r} is neither an object of metrics nor 'absent'")
            numbers(row, f"per_class {name!r}")
    if not full:
        return
    if not isinstance(metrics["data"], str) or not isinstance(metrics["split"], str):
        raise ValueError(f"{flag} {path}: 'data' and 'split' must be strings")
    if isinstance(metrics["n_images"], bool) or not isinstance(metrics["n_images"], int):
        raise ValueError(f"{flag} {path}: 'n_images' must be an integer")
    n_gt = metrics["n_gt"]
    if not isinstance(n_gt, dict) or not all(isinstance(v, int) and not isinstance(v, bool) for v in n_gt.values()):
        raise ValueError(f"{flag} {path}: 'n_gt' must be an object of integer counts")
    classes = metrics.get("classes", [])
    if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
        raise ValueError(f"{flag} {path}: 'classes' must be a list of names")


def check_name(name: str) -> str:
    """``--name``: a plain file name (no folder part, no ``..``), so every file stays in ``--out``."""
    if not name or name in (".", "..") or Path(name).name != name or "/" in name or os.sep in name \
            or name.startswith("."):
        raise ValueError(f"--name {name!r}: must be a plain file name (no folder, no '..', not hidden): "
                         "the files are written into --out")
    return name


def _fmt(v) -> str:
    return f"{v:.1f}" if isinstance(v, (int, float)) else str(v)


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="training run folder (final.pt, run.json, log.csv)")
    ap.add_argument("--checkpoint", default=None,
                    help="the weights to ship (default RUN/final.pt); without --run, a checkpoint with a history")
    ap.add_argument("--data", required=True, help="the generated dataset root it was trained on")
    ap.add_argument("--instances", type=int, default=None,
                    help="without --run, for a checkpoint with no training_data record: the observations "
                         "the last stage trained on (its run.json 'instances')")
    ap.add_argument("--frames", type=int, default=None,
                    help="without --run, for a checkpoint with no training_data record: the last stage's "
                         "training frames, the first N of --data's train split")
    ap.add_argument("--eval", required=True, help="scripts/eval.py output folder on the test split")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "ssp_pose" / "checkpoints"))
    ap.add_argument("--name", default="ssp_pose_d_cpu")
    ap.add_argument("--previous-eval", default=None,
                    help="scripts/eval.py output of the previous shipped model on the same test split")
    args = ap.parse_args(argv)
    try:
        ship(args)
    except ValueError as e:
        return fail(e)
    except (OSError, KeyError, TypeError, AttributeError) as e:  # a run.json / meta.json of another shape
        return fail(f"an input file of --run / --data / --eval is not what scripts/train.py, generate_scenes.py "
                    f"and eval.py write ({type(e).__name__}: {e})")
    return 0


def ship(args: argparse.Namespace) -> None:
    """Read and check every input, build the checkpoint and its card in memory, then write them."""
    check_name(args.name)
    if args.run is None and args.checkpoint is None:
        raise ValueError("give --run (a training run folder) or --checkpoint (a shipped checkpoint)")
    run = Path(args.run) if args.run else None
    source = Path(args.checkpoint) if args.checkpoint else run / "final.pt"
    data, ev, out = Path(args.data), Path(args.eval), Path(args.out)
    needed = [source, ev / "metrics.json", data / "meta.json"] + ([run / "run.json"] if run else [])
    for path in needed:
        if not path.exists():
            raise ValueError(f"{path} is missing")
    # every input read and checked before anything is written: a refused run leaves the shipped
    # checkpoint and its card as they were
    metrics = read_metrics(ev, "--eval")
    previous = read_metrics(Path(args.previous_eval), "--previous-eval", ("mean", "per_class")) \
        if args.previous_eval else None
    ckpt = read_checkpoint(source, "--checkpoint" if args.checkpoint else "--run")
    ckpt["model"] = half_weights(ckpt["model"])
    cfg = ckpt["config"]
    if run is not None:
        chain, history = run_chain(run)
        for r in chain:
            fin = ckpt if r == run and args.checkpoint is None else read_checkpoint(r / "final.pt", "--run chain:")
            run_json = json.loads((r / "run.json").read_text())
            history.append({"run": r.name, "steps": int(fin["step"]), "seed": fin["config"]["train"]["seed"],
                            "batch_size": fin["config"]["train"]["batch_size"],
                            "n_points": fin["config"]["model"]["n_points"],
                            "hours": training_wall_s(r / "log.csv", fin["config"]["train"]["batch_size"]) / 3600,
                            "data": folder_names(run_json.get("data")),
                            "rotation_deg": run_json.get("rotation_deg")})  # None: the default
        recorded = json.loads((run / "run.json").read_text()).get("instances")
        stats = training_data_stats(data, instances=recorded[0] if recorded else None)
    else:
        history = list(ckpt.get("history") or [])
        if not history:
            raise ValueError(f"--checkpoint {source}: no history (not a shipped checkpoint); give --run")
        stats = ckpt.get("training_data")
        if stats is None:
            for name in ("instances", "frames"):
                if getattr(args, name) is not None and getattr(args, name) < 1:
                    raise ValueError(f"--{name} must be at least 1, got {getattr(args, name)}")
            if (args.instances is None) == (args.frames is None):
                raise ValueError(f"--checkpoint {source} has no training_data record: give --instances "
                                 f"(the observations its last stage trained on) or --frames (its training frames)")
            stats = training_data_stats(data, instances=args.instances, max_frames=args.frames)
            if args.instances is not None and stats["observations"] < args.instances:
                raise ValueError(f"--data {data}: its train split holds {stats['observations']} "
                                 f"observations, fewer than --instances {args.instances}")
            if args.frames is not None and stats["frames"] < args.frames:
                raise ValueError(f"--data {data}: its train split holds {stats['frames']} frames, "
                                 f"fewer than --frames {args.frames}")
    ckpt["history"] = history
    ckpt["training_data"] = stats
    # Everything is built in memory first; the files are written only once all of it is.
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    weights = buffer.getvalue()
    chain_dirs = reversed(chain) if run is not None else []
    curves = next((r / "curves.png" for r in chain_dirs if (r / "curves.png").exists()), None)
    curves_bytes = curves.read_bytes() if curves is not None else None
    if curves is None and (out / "curves.png").exists():
        curves = out / "curves.png"  # re-shipped: the last stage's curves, already there

    test_meta = Path(metrics["data"]) / "meta.json"  # the set eval.py scored
    test = {}
    if test_meta.is_file():
        try:
            splits = json.loads(test_meta.read_text()).get("splits", {})
            test = splits.get(metrics["split"]) or {}
        except (OSError, ValueError, AttributeError):  # unreadable or not this generator's: no details
            test = {}
        test = test if isinstance(test, dict) else {}
    n_params = sum(v.numel() for v in ckpt["model"].values())
    steps = sum(h["steps"] for h in history)
    samples = sum(h["steps"] * h["batch_size"] for h in history)
    wall = 3600 * sum(h["hours"] for h in history)
    stages = "; ".join(f"`{h['run']}` {h['steps']} steps at {h.get('n_points', '?')} points, seed {h['seed']}, "
                       + (f"turns up to {h['rotation_deg']:g} deg, " if h.get("rotation_deg") is not None else "")
                       + f"{h['hours']:.2f} h" for h in history)
    lines = [
        f"# Model card: `{args.name}.pt`", "",
        f"SSP-Pose, config `{cfg['name']}` (row D of the paper's Table II: Direct, Prior, Sym. loss, Sym. recon,"
        " Removal), trained on synthetic simdata scenes only"
        + (f", in {len(history)} stages (each a warm restart of the one before: `scripts/train.py --init`)."
           if len(history) > 1 else ", from scratch."), "",
        "## Training", "",
        f"- data: {stats['frames']} frames, **{stats['observations']} object observations** of "
        f"**{stats['distinct_shapes']} distinct training-split shapes** (`scripts/generate_scenes.py --seed "
        f"{stats['seed']} --split train`, 640x480, default noise; code {stats['code_version']})",
        f"- steps: {steps} in all, {samples} samples ({stages}); the last stage: batch "
        f"{cfg['train']['batch_size']}, Ranger lr {cfg['train']['lr']}, {cfg['train'].get('warmup_steps', 0)} "
        f"warm-up steps, flat then cosine from {cfg['train']['anneal_start']:.0%}",
        f"- training time: {wall / 3600:.2f} h (summed from log.csv; data loading included)",
        f"- hardware: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, no GPU"
        f" (torch {torch.__version__})",
        f"- parameters: {n_params / 1e6:.2f} M, stored in fp16 ({len(weights) / 1e6:.1f} MB)",
        f"- config: {json.dumps(cfg['model'])}",
    ]
    if ckpt.get("ema"):
        lines.append(f"- weights: the last stage's exponential moving average (decay {ckpt['ema']:g}) of its weights "
                     "and batch-norm statistics (`scripts/train.py --ema`, `final_ema.pt`)")
    lines += [
        "",
        "## Held-out test metrics (NOCS protocol, GT masks)", "",
        f"Test set: `{Path(metrics['data']).name}` split {metrics['split']}, {metrics['n_images']} images, {sum(metrics['n_gt'].values())}"
        f" objects ({test.get('num_scenes')} scenes x {test.get('frames_per_scene')} frames, seed {test.get('seed')}),"
        f" unseen test-split instances; {metrics.get('label', '')}; "
        f"mean over {', '.join(metrics.get('classes', []))}.", "",
        "| class | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|",
        "| **mean** | " + " | ".join(_fmt(metrics["mean"][m]) for m in METRICS) + " |",
    ]
    for name, row in metrics["per_class"].items():
        lines.append(f"| {name} | " + " | ".join(_fmt(row[m]) if isinstance(row, dict) else "absent" for m in METRICS) + " |")
    if previous is not None:
        lines += ["", "The previous shipped model on the same test split (`scripts/eval.py`, same command):", "",
                  "| class | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|",
                  "| **mean** | " + " | ".join(_fmt(previous["mean"][m]) for m in METRICS) + " |"]
        for name, row in previous["per_class"].items():
            lines.append(f"| {name} | " + " | ".join(_fmt(row[m]) if isinstance(row, dict) else "absent"
                                                    for m in METRICS) + " |")
    if curves is not None:
        lines += ["", "## Training curves", "", "Loss terms and the validation subset's NOCS metrics against "
                  "steps (the last stage's `curves.png`):", "", "![training curves](curves.png)"]
    lines += ["", f"Trained on a 2-core CPU for as long as was practical: far fewer steps than the"
              f" paper's 150 epochs x 1000 batches, at a quarter of its width and {cfg['model']['n_points']}"
              " points; it is a working baseline, not a reproduction of the paper's numbers. Continue it with"
              " `scripts/train.py --init`.", ""]
    card = "\n".join(lines)
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_save(out / f"{args.name}.pt", lambda f: f.write(weights), fsync=True)
        if curves_bytes is not None:
            atomic_save(out / "curves.png", lambda f: f.write(curves_bytes))
        atomic_write_text(out / "MODEL_CARD.md", card)
    except OSError as e:
        raise ValueError(f"--out {out}: cannot write ({e.strerror or e})") from None
    print(f"wrote {out / (args.name + '.pt')} and {out / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    sys.exit(main())
