"""Grasp success against pose error: an estimator's episodes beside the noisy sweep's curves.

    python scripts/rollout.py --policy estimator --estimator my_estimators:ssp_estimator \\
        --episodes 10 --seed 9000 --out out/grasp_est
    python scripts/rollout.py --policy noisy --sweep --episodes 6 --seed 9000 --out out/sweep
    python bench/grasp_error.py --run out/grasp_est --sweep out/sweep --out docs/grasp_error_success.png

Reads ``RUN/episodes.jsonl`` (of one or more ``--run`` folders, pooled) (each pose-driven episode's ``rot_err_deg``, ``trans_err_cm`` and
success, :mod:`grasp_env.benchmark`) and ``SWEEP/summary.json`` (``rollout.py --sweep``: success at
controlled rotation and translation errors), bins the run's episodes by their rotation and by their
translation error, prints success per bin with its 95 % Wilson interval, and plots both beside
the sweep's pooled curves (two panels: rotation, translation). The estimator's errors come
together (an episode with a 10° error may also be 2 cm off); the sweep's come one at a time.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from grasp_env.benchmark import rate  # noqa: E402
from simdata.utils.atomic import atomic_savefig  # noqa: E402
from simdata.utils.cli import OneLineParser  # noqa: E402

ROT_BINS_DEG = (0.0, 5.0, 10.0, 20.0, 40.0, 180.0)
TRANS_BINS_CM = (0.0, 1.0, 2.0, 4.0, 1e9)


def binned(records: list[dict], key: str, edges) -> list[dict]:
    """Success of the records per bin of ``key`` ([lo, hi)); each bin's median error as its x."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        rs = [r for r in records if key in r and lo <= r[key] < hi]
        if rs:
            out.append({"lo": lo, "hi": hi, "error": float(np.median([r[key] for r in rs])),
                        **rate(sum(bool(r["success"]) for r in rs), len(rs))})
    return out


def plot(run_bins: dict, sweep: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, key, label in ((axes[0], "rotation", "rotation error (deg)"),
                           (axes[1], "translation", "translation error (cm)")):
        pts = sweep[key]
        x, y = [p["error"] for p in pts], [p["success_rate"] for p in pts]
        ax.errorbar(x, y, yerr=np.maximum([np.subtract(y, [p["ci95"][0] for p in pts]),
                                           np.subtract([p["ci95"][1] for p in pts], y)], 0),
                    fmt="s--", color="tab:gray", capsize=3, label="noisy gt (one error at a time)")
        bins = run_bins[key]
        x, y = [b["error"] for b in bins], [b["success_rate"] for b in bins]
        ax.errorbar(x, y, yerr=np.maximum([np.subtract(y, [b["ci95"][0] for b in bins]),
                                           np.subtract([b["ci95"][1] for b in bins], y)], 0),
                    fmt="o-", color="tab:blue", capsize=3, lw=2, label="estimator (binned episodes)")
        for b in bins:
            ax.annotate(str(b["episodes"]), (b["error"], b["success_rate"]), textcoords="offset points",
                        xytext=(4, 4), fontsize=7, color="tab:blue")
        ax.set_xlabel(label)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("grasp success (95 % CI)")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=9)
    atomic_savefig(path, fig, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> dict:
    ap = OneLineParser(description=__doc__.split("\n\n")[0], error_prefix="grasp_error.py: ")
    ap.add_argument("--run", required=True, nargs="+", help="rollout.py output folders of a pose-driven policy")
    ap.add_argument("--sweep", required=True, help="a rollout.py --sweep output folder")
    ap.add_argument("--out", required=True, help="the PNG to write")
    a = ap.parse_args(argv)
    runs, summary = [Path(r) / "episodes.jsonl" for r in a.run], Path(a.sweep) / "summary.json"
    for flag, path in [("--run", r) for r in runs] + [("--sweep", summary)]:
        if not path.is_file():
            ap.error(f"{flag}: {path} not found")
    try:
        records = [json.loads(line) for r in runs for line in r.read_text().splitlines() if line.strip()]
        doc = json.loads(summary.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        ap.error(f"cannot read the run or the sweep ({e})")
    if "sweep" not in doc:
        ap.error(f"--sweep: {summary} holds no sweep (run rollout.py --sweep)")
    if not any("rot_err_deg" in r for r in records):
        ap.error(f"--run: {' '.join(a.run)}: no pose errors (a policy without a pose?)")
    run_bins = {"rotation": binned(records, "rot_err_deg", ROT_BINS_DEG),
                "translation": binned(records, "trans_err_cm", TRANS_BINS_CM)}
    cfg = doc.get("config", {})
    title = (f"{len(records)} estimator episodes ({', '.join(sorted({r['category'] for r in records}))}) vs "
             f"the noisy sweep ({cfg.get('episodes', '?')} per category and point, {cfg.get('noise_axis', '?')} axis)")
    plot(run_bins, doc["sweep"], Path(a.out), title)
    for key, unit in (("rotation", "deg"), ("translation", "cm")):
        for b in run_bins[key]:
            print(f"{key} [{b['lo']:g}, {b['hi']:g}) {unit}: success {b['success_rate']:.2f} "
                  f"[{b['ci95'][0]:.2f}, {b['ci95'][1]:.2f}] n={b['episodes']} (median error {b['error']:.2f})")
    ok = sum(bool(r["success"]) for r in records)
    print(f"estimator run: success {ok}/{len(records)}; wrote {a.out}")
    return run_bins


if __name__ == "__main__":
    main()
