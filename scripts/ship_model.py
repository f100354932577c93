#!/usr/bin/env python
"""Package a trained run as the shipped checkpoint, with its model card.

    python scripts/ship_model.py --run RUN_DIR --data DATA_ROOT --eval EVAL_DIR [--out ssp_pose/checkpoints]

Writes ``ssp_pose_d_cpu.pt`` (``{"config", "model", "step", ...}``, weights in fp16 to stay small;
``Predictor.from_checkpoint`` casts them back to fp32) and ``MODEL_CARD.md``: config, training data
(frames, object observations, distinct training shapes, seed), steps, wall time, hardware, and the
NOCS metrics measured by ``scripts/eval.py`` on the held-out test split (unseen instances).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import torch

from simdata import nocs_io
from simdata.utils.atomic import atomic_save, atomic_write_text

METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm")


def training_data_stats(root: Path, split: str = "train") -> dict:
    """Frames, labelled object observations and distinct shapes of a generated split."""
    frames, observations, models = 0, 0, set()
    for entry in nocs_io.read_list(root / "CAMERA" / f"{split}_list.txt"):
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


def run_chain(run: Path) -> list[Path]:
    """The run and, for a warm restart (``run.json`` "init"), the runs it started from, oldest first."""
    chain = [run]
    while True:
        init = json.loads((chain[-1] / "run.json").read_text()).get("init")
        if not init:
            return chain[::-1]
        parent = Path(init).parent
        if parent in chain or not (parent / "run.json").exists() or not (parent / "log.csv").exists():
            raise SystemExit(f"error: {chain[-1] / 'run.json'}: its --init {init} is not in a run folder "
                             f"with run.json and log.csv (needed for the model card)")
        chain.append(parent)


def _fmt(v) -> str:
    return f"{v:.1f}" if isinstance(v, (int, float)) else str(v)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="training run folder (final.pt, run.json, log.csv)")
    ap.add_argument("--data", required=True, help="the generated dataset root it was trained on")
    ap.add_argument("--eval", required=True, help="scripts/eval.py output folder on the test split")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "ssp_pose" / "checkpoints"))
    ap.add_argument("--name", default="ssp_pose_d_cpu")
    args = ap.parse_args(argv)
    run, data, ev, out = Path(args.run), Path(args.data), Path(args.eval), Path(args.out)
    for path in (run / "final.pt", run / "run.json", ev / "metrics.json", data / "meta.json"):
        if not path.exists():
            raise SystemExit(f"error: {path} is missing")
    ckpt = torch.load(run / "final.pt", map_location="cpu", weights_only=True)
    ckpt["model"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    atomic_save(out / f"{args.name}.pt", lambda f: torch.save(ckpt, f), fsync=True)

    metrics = json.loads((ev / "metrics.json").read_text())
    stats = training_data_stats(data)
    test_meta = Path(metrics["data"]) / "meta.json"  # the set eval.py scored
    test = json.loads(test_meta.read_text())["splits"].get(metrics["split"], {}) if test_meta.exists() else {}
    cfg = ckpt["config"]
    n_params = sum(v.numel() for v in ckpt["model"].values())
    chain = run_chain(run)
    walls = [training_wall_s(r / "log.csv", cfg["train"]["batch_size"]) for r in chain]
    finals = [ckpt if r == run else torch.load(r / "final.pt", map_location="cpu", weights_only=True) for r in chain]
    steps = [int(c["step"]) for c in finals]
    seeds = [c["config"]["train"]["seed"] for c in finals]
    wall = sum(walls)
    stages = "; ".join(f"`{r.name}` {n} steps, seed {sd}, {w / 3600:.2f} h"
                       for r, n, sd, w in zip(chain, steps, seeds, walls))
    lines = [
        f"# Model card: `{args.name}.pt`", "",
        f"SSP-Pose, config `{cfg['name']}` (row D of the paper's Table II: Direct, Prior, Sym. loss, Sym. recon,"
        " Removal), trained on synthetic simdata scenes only"
        + (f", in {len(chain)} stages (each a warm restart of the one before: `scripts/train.py --init`)."
           if len(chain) > 1 else ", from scratch."), "",
        "## Training", "",
        f"- data: {stats['frames']} frames, **{stats['observations']} object observations** of "
        f"**{stats['distinct_shapes']} distinct training-split shapes** (`scripts/generate_scenes.py --seed "
        f"{stats['seed']} --split train`, 640x480, default noise; code {stats['code_version']})",
        f"- steps: {sum(steps)} at batch {cfg['train']['batch_size']} ({sum(steps) * cfg['train']['batch_size']} "
        f"samples; {stages}), Ranger lr {cfg['train']['lr']}, flat then cosine from "
        f"{cfg['train']['anneal_start']:.0%} in each stage",
        f"- training time: {wall / 3600:.2f} h (summed from log.csv; data loading included)",
        f"- hardware: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, no GPU"
        f" (torch {torch.__version__})",
        f"- parameters: {n_params / 1e6:.2f} M, stored in fp16 ({(out / f'{args.name}.pt').stat().st_size / 1e6:.1f} MB)",
        f"- config: {json.dumps(cfg['model'])}", "",
        "## Held-out test metrics (NOCS protocol, GT masks)", "",
        f"Test set: `{metrics['data']}` split {metrics['split']}, {metrics['n_images']} images, {sum(metrics['n_gt'].values())}"
        f" objects ({test.get('num_scenes')} scenes x {test.get('frames_per_scene')} frames, seed {test.get('seed')}),"
        f" unseen test-split instances; {metrics.get('label', '')}; "
        f"mean over {', '.join(metrics.get('classes', []))}.", "",
        "| class | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|",
        "| **mean** | " + " | ".join(_fmt(metrics["mean"][m]) for m in METRICS) + " |",
    ]
    for name, row in metrics["per_class"].items():
        lines.append(f"| {name} | " + " | ".join(_fmt(row[m]) if isinstance(row, dict) else "absent" for m in METRICS) + " |")
    lines += ["", "Trained on a 2-core CPU for as long as was practical: far fewer steps than the"
              " paper's 150 epochs x 1000 batches, at a quarter of its width and 256 points; it is a working"
              " baseline, not a reproduction of the paper's numbers. Continue it with `scripts/train.py --init`.", ""]
    atomic_write_text(out / "MODEL_CARD.md", "\n".join(lines))
    print(f"wrote {out / (args.name + '.pt')} and {out / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    main()
