"""Logging helpers of the trainer: the CSV log, TensorBoard, running means, the curves plot.

``log.csv`` has a fixed header: ``step, epoch, lr, samples_per_s, grad_norm``, then every loss
term (the mean over the steps since the previous row), then, on the rows where the validation
subset was evaluated, its ``val_*`` metrics (empty elsewhere). :func:`plot_curves` draws
``curves.png`` from it: the loss groups and the validation metrics against steps.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import torch

from simdata.utils.atomic import atomic_savefig, atomic_write_text


class CsvLog:
    """``log.csv`` with a fixed header. Opening for a resume drops rows past the checkpoint's
    step (they will be redone); a header that differs from this run's is an error."""

    def __init__(self, path: Path, columns: list[str], resume_step: int | None):
        self.path, self.columns = path, columns
        keep: list[list[str]] = []
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            if rows and rows[0] != columns:
                raise ValueError(f"{path}: its columns {rows[0]} differ from this run's {columns}")
            keep = [r for r in rows[1:] if r and int(r[0]) <= resume_step]
        buf = io.StringIO()
        csv.writer(buf).writerows([columns] + keep)
        atomic_write_text(path, buf.getvalue())
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)

    def write(self, row: dict[str, float]) -> None:
        def cell(c):
            if c not in row or row[c] is None:
                return ""
            return int(row[c]) if c in ("step", "epoch") else repr(float(row[c]))
        self.writer.writerow([cell(c) for c in self.columns])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def tensorboard_writer(path: Path):
    """A ``SummaryWriter`` when TensorBoard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))


class RunningMean:
    """Sum of a fixed list of scalar tensors over steps, on their device (no sync a step)."""

    def __init__(self):
        self.sums: torch.Tensor | None = None
        self.count = 0

    def add(self, values: list[torch.Tensor]) -> None:
        v = torch.stack([x.detach() for x in values]).double()
        self.sums = v if self.sums is None else self.sums + v
        self.count += 1

    def pop(self) -> tuple[torch.Tensor, int]:
        """The mean since the last pop and the number of steps in it; resets."""
        mean, n = self.sums / self.count, self.count
        self.sums, self.count = None, 0
        return mean, n


def read_log(path: Path) -> dict[str, list[float]]:
    """Columns of a ``log.csv`` as float lists (empty cells NaN)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    cols: dict[str, list[float]] = {c: [] for c in rows[0]}
    for r in rows[1:]:
        for c, v in zip(rows[0], r):
            cols[c].append(float(v) if v != "" else math.nan)
    return cols


LOSS_GROUPS = ("total", "L_pose", "L_SP", "L_mask", "L_recon", "L_con")
VAL_METRICS = ("val_IoU50", "val_IoU75", "val_5deg2cm", "val_5deg5cm", "val_10deg5cm")


def plot_curves(log_csv: Path, out_png: Path, title: str = "") -> Path | None:
    """``curves.png``: loss groups (log scale) and validation metrics (%) against steps."""
    cols = read_log(log_csv)
    if not cols.get("step"):
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_v) = plt.subplots(1, 2, figsize=(11, 4))
    steps = cols["step"]
    for k in LOSS_GROUPS:
        if k in cols and any(v > 0 for v in cols[k] if not math.isnan(v)):
            ax_l.plot(steps, cols[k], label=k, lw=1)
    ax_l.set_yscale("log")
    ax_l.set_xlabel("step")
    ax_l.set_title("training loss (mean per log row)")
    ax_l.legend(fontsize=7)
    for k in VAL_METRICS:
        pts = [(s, v) for s, v in zip(steps, cols.get(k, [])) if not math.isnan(v)]
        if pts:
            line, = ax_v.plot(*zip(*pts), marker="o", ms=3, label=k[4:])
            ema = [(s, v) for s, v in zip(steps, cols.get(f"ema_{k}", [])) if not math.isnan(v)]
            if ema:  # --ema: the averaged weights, dashed in the same colour
                ax_v.plot(*zip(*ema), ls="--", marker="x", ms=3, color=line.get_color(), label=f"{k[4:]} (EMA)")
    ax_v.set_xlabel("step")
    ax_v.set_ylabel("%")
    ax_v.set_title("validation subset (NOCS protocol, mean over classes)")
    if ax_v.lines:
        ax_v.legend(fontsize=7)
    else:
        ax_v.text(0.5, 0.5, "no validation in this run\n(scripts/train.py --val-data DATA)", ha="center",
                  va="center", transform=ax_v.transAxes, color="0.4")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(out_png, fig, dpi=90)
    plt.close(fig)
    return out_png
