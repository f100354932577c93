"""Roll out a grasp policy in ``grasp_env/CategoryGrasp-v0`` and summarise grasp success.

    python scripts/rollout.py --policy gt --episodes 10 --seed 0 --out out/grasp_gt
    python scripts/rollout.py --policy ssp --checkpoint ckpt.pt --episodes 10 --out out/grasp_ssp
    python scripts/rollout.py --policy ssp --refine icp --episodes 10 --out out/grasp_ssp_icp
    python scripts/rollout.py --policy noisy --noise-rot 10 --noise-trans 1 --episodes 10 --out out/n
    python scripts/rollout.py --policy noisy --sweep --episodes 5 --out out/sweep

``--episodes`` episodes per category (one target category per environment; episode i of a
category uses seed S + i, so every policy sees the same scenes). Writes ``OUT/summary.json``
(success rate overall and per category with Wilson 95 % intervals, failure reasons, planner
verdicts, the config), ``OUT/episodes.jsonl`` and a plot (``OUT/success.png``, or ``OUT/sweep.png``
with ``--sweep``: success against rotation error at zero translation error and against
translation error at zero rotation error). Each episode of a pose-driven policy also records the
errors of the pose the planner used against the ground truth (``rot_err_deg``: the y-axis angle
for bottle, bowl and can; ``trans_err_cm``; ``size_err``: mean relative error of the three
extents), and for ``ssp --refine icp`` those of the estimate before the refinement (``est_*``);
``summary.json`` has their medians per category.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
import io
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402

import grasp_env  # noqa: E402,F401  (registers the environment)
from grasp_env.env import FAILURE_REASONS  # noqa: E402
from grasp_env.policies import POLICIES, REFINE_MODES, _gt_target_and_obstacles, make_policy  # noqa: E402
from simdata import categories  # noqa: E402
from simdata.nocs_io import atomic_write_bytes  # noqa: E402
from ssp_pose.evaluate import rotation_translation_error  # noqa: E402

SWEEP_ROT_DEG = (0.0, 5.0, 10.0, 20.0, 30.0, 45.0)
SWEEP_TRANS_CM = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0)


@dataclasses.dataclass
class RolloutConfig:
    policy: str
    episodes: int
    seed: int
    out: str
    categories: tuple[str, ...]
    checkpoint: str | None = None
    noise_rot: float = 0.0
    noise_trans: float = 0.0
    noise_size: float = 0.0
    sweep: bool = False
    num_objects: tuple[int, int] = (1, 3)
    image_width: int = 640
    image_height: int = 480
    device: str = "cpu"
    refine: str = "none"


def pose_errors(category: str, R, t, size, gt: tuple) -> dict:
    """Errors of a box pose (R, t, size) against the ground-truth one ``gt`` = (R, t, size): the NOCS
    protocol's rotation (y-axis angle for y-symmetric categories) and translation errors."""
    def rt(R_, t_):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_, t_
        return T

    R_gt, t_gt, size_gt = (np.asarray(v, dtype=np.float64) for v in gt)
    rot, trans = rotation_translation_error(rt(R, t), rt(R_gt, t_gt), category, clip=True)
    return {"rot_err_deg": rot, "trans_err_cm": trans,
            "size_err": float(np.mean(np.abs(np.asarray(size, dtype=np.float64) / size_gt - 1)))}


def _episode_errors(category: str, meta: dict, info: dict) -> dict:
    if "pose_R" not in meta:
        return {}
    (gt, _) = _gt_target_and_obstacles(info)
    out = pose_errors(category, meta["pose_R"], meta["pose_t"], meta["pose_size"], gt)
    if "refine" in meta:
        est = pose_errors(category, meta["estimate_R"], meta["estimate_t"], meta["estimate_size"], gt)
        out.update({f"est_{k}": v for k, v in est.items()}, refine_accepted=bool(meta["refine"]["accepted"]))
    return out


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    phat = successes / n
    denom = 1 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * np.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    # exact at the ends (the formula gives 0 and 1 there; floating point gives 1 - 1e-16)
    return (0.0 if successes == 0 else float(lo)), (1.0 if successes == n else float(hi))


def rate(successes: int, n: int) -> dict:
    lo, hi = wilson_interval(successes, n)
    return {"success_rate": successes / n if n else None, "successes": successes, "episodes": n,
            "ci95": [lo, hi]}


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def run_episodes(cfg: RolloutConfig, policy_kwargs: dict, log=print) -> list[dict]:
    """Run ``cfg.episodes`` episodes per category; one record per episode."""
    records = []
    for cat in cfg.categories:
        env = gym.make("grasp_env/CategoryGrasp-v0", categories=(cat,), num_objects=cfg.num_objects,
                       image_width=cfg.image_width, image_height=cfg.image_height)
        policy = make_policy(cfg.policy, checkpoint=cfg.checkpoint, seed=cfg.seed, device=cfg.device,
                             refine=cfg.refine, **policy_kwargs)
        try:
            for i in range(cfg.episodes):
                t0 = time.perf_counter()
                obs, info = env.reset(seed=cfg.seed + i)
                action, meta = policy.act(obs, info)
                errors = _episode_errors(cat, meta, info)
                obs, reward, terminated, truncated, info = env.step(action)
                rec = {
                    "category": cat, "seed": cfg.seed + i, "success": bool(info["success"]),
                    "failure_reason": info["failure_reason"], "lift_height_m": float(info["lift_height_m"]),
                    "planner": meta.get("planner"), "template": meta.get("template"),
                    "physics_error": bool(info["physics_error"]), "wall_s": time.perf_counter() - t0,
                    **errors, **{k: v for k, v in policy_kwargs.items()},
                }
                records.append(rec)
                log(f"{cat} seed={rec['seed']} success={rec['success']} reason={rec['failure_reason']} "
                    f"planner={rec['planner']} template={rec['template']} ({rec['wall_s']:.1f} s)")
        finally:
            policy.close()
            env.close()
    return records


def summarise(records: list[dict]) -> dict:
    by_cat = collections.defaultdict(list)
    for r in records:
        by_cat[r["category"]].append(r)
    out = rate(sum(r["success"] for r in records), len(records))
    out["per_category"] = {c: rate(sum(r["success"] for r in rs), len(rs)) for c, rs in by_cat.items()}
    reasons = collections.Counter(r["failure_reason"] for r in records if not r["success"])
    out["failure_reasons"] = {k: reasons.get(k, 0) for k in FAILURE_REASONS}
    out["planner_verdicts"] = dict(collections.Counter(str(r["planner"]) for r in records))
    keys = [k for k in ("rot_err_deg", "trans_err_cm", "size_err", "est_rot_err_deg", "est_trans_err_cm",
                        "est_size_err") if any(k in r for r in records)]
    if keys:
        out["median_pose_errors"] = {
            c: {k: float(np.median([r[k] for r in rs if k in r])) for k in keys if any(k in r for r in rs)}
            for c, rs in by_cat.items()}
    return out


def plot_success(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = list(summary["per_category"])
    vals = [summary["per_category"][c]["success_rate"] for c in cats] + [summary["success_rate"]]
    cis = [summary["per_category"][c]["ci95"] for c in cats] + [summary["ci95"]]
    names = cats + ["all"]
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2, 3.5))
    err = np.maximum(np.array([[v - lo, hi - v] for v, (lo, hi) in zip(vals, cis)]).T, 0.0)  # float rounding
    ax.bar(names, vals, yerr=err, capsize=4, color=["tab:blue"] * len(cats) + ["tab:gray"])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("grasp success (95 % Wilson CI)")
    ax.set_title(title)
    atomic_savefig(fig, path)
    plt.close(fig)


def plot_sweep(sweep: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for ax, key, label in ((axes[0], "rotation", "rotation error (deg)"),
                           (axes[1], "translation", "translation error (cm)")):
        pts = sweep[key]
        x = [pt["error"] for pt in pts]
        y = [pt["success_rate"] for pt in pts]
        lo = [pt["ci95"][0] for pt in pts]
        hi = [pt["ci95"][1] for pt in pts]
        ax.plot(x, y, "o-")
        ax.fill_between(x, lo, hi, alpha=0.2)
        ax.set_xlabel(label)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("grasp success (95 % Wilson CI)")
    fig.suptitle(title)
    atomic_savefig(fig, path)
    plt.close(fig)


def parse_args(argv=None) -> RolloutConfig:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, choices=POLICIES)
    ap.add_argument("--episodes", type=int, default=10, help="episodes per category")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--checkpoint", default=None, help="ssp policy: checkpoint (default: the shipped one)")
    ap.add_argument("--categories", default=",".join(categories.NAMES))
    ap.add_argument("--noise-rot", type=float, default=0.0, help="degrees")
    ap.add_argument("--noise-trans", type=float, default=0.0, help="cm")
    ap.add_argument("--noise-size", type=float, default=0.0, help="fraction")
    ap.add_argument("--sweep", action="store_true", help="success against rotation / translation error")
    ap.add_argument("--num-objects", default="1,3", help="min,max objects per scene")
    ap.add_argument("--image-size", default="640x480", help="WxH")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--refine", default="none", choices=REFINE_MODES,
                    help="ssp policy: refine the estimate on the depth image before planning "
                         "(icp: fit the category prior to the target's points, grasp_env.refine)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    cats = tuple(c for c in a.categories.split(",") if c)
    for c in cats:
        if c not in categories.NAMES:
            ap.error(f"--categories: unknown category {c!r}; known: {list(categories.NAMES)}")
    if a.sweep and a.policy != "noisy":
        ap.error("--sweep needs --policy noisy")
    if a.refine != "none" and a.policy != "ssp":
        ap.error("--refine applies to --policy ssp only")
    try:
        lo, hi = (int(v) for v in a.num_objects.split(","))
        w, h = (int(v) for v in a.image_size.lower().split("x"))
    except ValueError:
        ap.error("--num-objects must be MIN,MAX and --image-size WxH")
    if a.policy == "ssp" and a.checkpoint is None:
        from ssp_pose.infer import SHIPPED_CHECKPOINT

        a.checkpoint = str(SHIPPED_CHECKPOINT)
    return RolloutConfig(a.policy, a.episodes, a.seed, a.out, cats, a.checkpoint, a.noise_rot, a.noise_trans,
                         a.noise_size, a.sweep, (lo, hi), w, h, a.device, a.refine)


def main(argv=None) -> dict:
    cfg = parse_args(argv)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    print("config:", json.dumps(dataclasses.asdict(cfg)))
    if cfg.sweep:
        sweep = {"rotation": [], "translation": []}
        records = []
        for key, values in (("rotation", SWEEP_ROT_DEG), ("translation", SWEEP_TRANS_CM)):
            for v in values:
                kw = {"noise_rot_deg": v if key == "rotation" else 0.0,
                      "noise_trans_cm": v if key == "translation" else 0.0, "noise_size_frac": cfg.noise_size}
                recs = run_episodes(cfg, kw)
                records += recs
                s = summarise(recs)
                sweep[key].append({"error": v, **{k: s[k] for k in ("success_rate", "ci95", "episodes")},
                                   "failure_reasons": s["failure_reasons"]})
        summary = {"config": dataclasses.asdict(cfg), "sweep": sweep, **summarise(records)}
    else:
        kw = {"noise_rot_deg": cfg.noise_rot, "noise_trans_cm": cfg.noise_trans, "noise_size_frac": cfg.noise_size} \
            if cfg.policy == "noisy" else {}
        records = run_episodes(cfg, kw)
        summary = {"config": dataclasses.asdict(cfg), **summarise(records)}
    atomic_write_text(out / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    if cfg.sweep:
        plot_sweep(summary["sweep"], out / "sweep.png", f"noisy GT poses, {', '.join(cfg.categories)}")
    else:
        plot_success(summary, out / "success.png",
                     f"policy {cfg.policy}" + (f" (refine {cfg.refine})" if cfg.refine != "none" else ""))
    print(json.dumps({k: summary[k] for k in ("success_rate", "ci95", "failure_reasons")}))
    for c, s in summary["per_category"].items():
        print(f"  {c:7s} {s['success_rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] n={s['episodes']}")
    return summary


if __name__ == "__main__":
    main()
