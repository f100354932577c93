"""Print the ablation table (paper Table II layout): our rows from ``scripts/eval.py`` outputs beside
the paper's REAL275 rows (different data: real images, Mask R-CNN masks, 150 GPU epochs).

    python scripts/ablation_table.py A1=out/eval_A1 A2=out/eval_A2 D=out/eval_D
    python scripts/ablation_table.py A1=out/eval_A1_s1,out/eval_A1_s2 D=out/eval_D_s1,out/eval_D_s2

Each ``ROW=DIR[,DIR...]`` names a row of Table II and one evaluation folder (``metrics.json``) per
training seed; with several seeds a cell is ``mean ± spread``, the spread being half the range over
the seeds (for two seeds: half their difference), so a gap between two rows is worth a claim only
where it exceeds both rows' spreads. The switches (Direct, Prior, ...) are read from the row name's
config, ``configs/<ROW>_cpu.yaml`` or ``configs/<ROW>.yaml``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from simdata.utils.cli import OneLineParser, fail  # noqa: E402
from ssp_pose.config import Config  # noqa: E402


class UsageError(ValueError):
    """A bad row spec or evaluation folder: one line on stderr, exit status 2."""


KEYS = ("IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm")
HEAD = ("IoU50", "IoU75", "5°2cm", "5°5cm", "10°5cm", "10°10cm")
#: Table II of the paper (REAL275, Mask R-CNN masks), same columns as KEYS.
PAPER_TABLE_II = {
    "A1": (82.9, 62.3, 26.9, 34.6, 72.7, 74.3),
    "A2": (81.1, 48.3, 10.6, 19.8, 55.9, 59.3),
    "A3": (83.3, 63.7, 27.5, 38.3, 72.0, 73.6),
    "B1": (83.2, 58.7, 30.5, 41.0, 71.2, 73.3),
    "B2": (78.3, 64.0, 31.1, 40.5, 74.7, 76.6),
    "C": (83.1, 66.0, 33.3, 42.1, 76.1, 78.0),
    "D": (82.3, 66.3, 34.7, 44.6, 77.8, 79.7),
}


def switches(row: str) -> str:
    for name in (f"{row}_cpu", row):
        path = REPO / "configs" / f"{name}.yaml"
        if path.is_file():
            c = Config.from_yaml(path)
            flags = (c.model.direct, c.model.prior, c.loss.sym_loss, c.model.sym_recon, c.loss.removal)
            return " | ".join("✓" if f else "" for f in flags)
    raise UsageError(f"no configs/{row}_cpu.yaml or configs/{row}.yaml for row {row!r}")


def read_mean(folder: str) -> dict:
    path = Path(folder) / "metrics.json"
    try:
        return json.loads(path.read_text())["mean"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"{path}: cannot read the mean metrics ({e})")


def cell(values: list[float]) -> str:
    """``12.3`` for one seed, ``12.3 ± 0.4`` (mean ± half the range) for several."""
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {(max(values) - min(values)) / 2:.1f}"


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0], error_prefix="ablation_table.py: ")
    ap.add_argument("rows", nargs="+", metavar="ROW=DIR[,DIR...]")
    args = ap.parse_args(argv)
    try:
        return _table(args.rows)
    except UsageError as e:
        return fail(e, prefix="ablation_table.py: ")


def _table(rows: list[str]) -> int:
    lines = ["| row | Direct | Prior | Sym. L | Sym. recon | Removal | " + " | ".join(HEAD) + " |",
             "|---" * (6 + len(HEAD)) + "|"]
    for spec in rows:
        row, sep, folder = spec.partition("=")
        if not sep:
            raise UsageError(f"{spec!r}: expected ROW=DIR")
        folders = [f for f in folder.split(",") if f]
        if not folders:
            raise UsageError(f"{spec!r}: no evaluation folder after '='")
        means = [read_mean(f) for f in folders]
        try:
            ours = " | ".join(cell([float(m[k]) for m in means]) for k in KEYS)
        except (KeyError, TypeError, ValueError) as e:
            raise UsageError(f"{spec}: a metrics.json lacks the metric {e}")
        flags = switches(row)
        seeds = f" ({len(folders)} seeds)" if len(folders) > 1 else ""
        lines.append(f"| **{row}** ours{seeds} | {flags} | {ours} |")
        if row in PAPER_TABLE_II:
            paper = " | ".join(f"{v:.1f}" for v in PAPER_TABLE_II[row])
            lines.append(f"| {row} paper (REAL275) | {flags} | {paper} |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
