"""The grasp benchmark: episodes of a policy in ``grasp_env/CategoryGrasp-v0``, pose errors, Wilson
intervals, failure tables and plots (``scripts/rollout.py`` is its command line).

An episode is fixed by its (category, seed): one environment per category, ``reset(seed=seed)``,
the policy re-seeded from the same seed (:meth:`reset` of the policies), one grasp. So a run gives
the same records for any number of worker processes (``run_episodes(..., workers=N)``). The noisy
policy's errors are drawn from (the run's ``seed``, the episode's seed): its episodes also depend on
the run's first seed.

Records (one dict per episode) hold the seed, success, failure reason, planner verdict, grasp
template, the wall time and, for pose-driven policies, the errors of the pose the planner used
against the ground truth (``rot_err_deg``: the y-axis angle for bottle, bowl and can; ``trans_err_cm``;
``size_err``: mean relative error of the three extents; ``est_*`` before a refinement).
"""
from __future__ import annotations

import collections
import dataclasses
import multiprocessing
import re
import time
from pathlib import Path

import numpy as np

from grasp_env.execution import FAILURE_REASONS
from grasp_env.policies import MASK_SOURCES, gt_target_and_obstacles, make_policy
from simdata.utils.atomic import atomic_savefig, atomic_write_bytes

SWEEP_ROT_DEG = (0.0, 10.0, 20.0, 40.0)
SWEEP_TRANS_CM = (0.0, 1.0, 2.0, 4.0)
ENV_ID = "grasp_env/CategoryGrasp-v0"


@dataclasses.dataclass
class RolloutConfig:
    """One benchmark run: ``episodes`` episodes per category, seeds ``seed .. seed + episodes - 1``."""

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
    refine: str = "icp"
    masks: str = "gt"
    workers: int = 1
    #: failed episodes whose diagnosis image is saved, per category
    failure_images: int = 3
    #: noisy policy: rotate about a random axis or this axis of the object (policies.NOISE_AXES)
    noise_axis: str = "random"
    #: sweep points (degrees, cm)
    sweep_rot_deg: tuple[float, ...] = SWEEP_ROT_DEG
    sweep_trans_cm: tuple[float, ...] = SWEEP_TRANS_CM
    #: the camera's depth as a sensor measures it (the env's ``depth_noise``); False: exact depth
    depth_noise: bool = True
    #: ssp policy: the predictor's rotation search of unsure estimates (ssp_pose.search); None:
    #: the Predictor's default (on with the pose head)
    rotation_search: bool | None = None
    #: ssp policy: point draws per instance the predictor averages (ssp_pose.ensemble)
    resamples: int = 1
    #: the env's target_in_view: targets never cut off by the image border
    target_in_view: bool = False
    #: estimator policy: ``MODULE:NAME`` of the estimator callable (grasp_env.exchange)
    estimator: str | None = None
    #: replay policy: the folder of each episode's poses (grasp_env.exchange.read_episode_pose)
    poses: str | None = None
    #: write each episode's observation here in the NOCS layout (grasp_env.exchange.export_episode)
    export: str | None = None


# ---- pose errors and intervals ------------------------------------------------------------------

def pose_errors(category: str, R, t, size, gt: tuple) -> dict:
    """Errors of a box pose (R, t, size) against the ground-truth one ``gt`` = (R, t, size): the NOCS
    protocol's rotation (y-axis angle for y-symmetric categories) and translation errors."""
    from ssp_pose.evaluate import rotation_translation_error

    def rt(R_, t_):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_, t_
        return T

    R_gt, t_gt, size_gt = (np.asarray(v, dtype=np.float64) for v in gt)
    rot, trans = rotation_translation_error(rt(R, t), rt(R_gt, t_gt), category, clip=True)
    return {"rot_err_deg": rot, "trans_err_cm": trans,
            "size_err": float(np.mean(np.abs(np.asarray(size, dtype=np.float64) / size_gt - 1)))}


def episode_errors(category: str, meta: dict, info: dict) -> dict:
    """Pose errors of the pose a policy planned on (``meta["pose_*"]``), and of its estimate before a
    refinement (``est_*``); {} for policies without a pose."""
    if "pose_R" not in meta:
        return {}
    gt, _ = gt_target_and_obstacles(info)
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
    """Success rate with its 95 % Wilson interval."""
    lo, hi = wilson_interval(successes, n)
    return {"success_rate": successes / n if n else None, "successes": successes, "episodes": n,
            "ci95": [lo, hi]}


# ---- episodes ---------------------------------------------------------------------------------

def make_env(cfg: RolloutConfig, category: str):
    import gymnasium as gym

    import grasp_env  # noqa: F401  (registers the environment)

    # pybullet's view of failures needs visual meshes (never freed by pybullet): only when asked
    return gym.make(ENV_ID, categories=(category,), num_objects=cfg.num_objects, image_width=cfg.image_width,
                    image_height=cfg.image_height, render_mode="rgb_array" if cfg.failure_images > 0 else None,
                    depth_noise=cfg.depth_noise, target_in_view=cfg.target_in_view,
                    task="category" if cfg.masks == "detect" else "instance")


def build_policy(cfg: RolloutConfig, policy_kwargs: dict):
    return make_policy(cfg.policy, checkpoint=cfg.checkpoint, seed=cfg.seed, device=cfg.device,
                       refine=cfg.refine, masks=cfg.masks, rotation_search=cfg.rotation_search,
                       resamples=cfg.resamples, estimator=cfg.estimator, poses=cfg.poses, **policy_kwargs)


def run_episode(env, policy, category: str, seed: int, policy_kwargs: dict | None = None,
                image: bool = False, export: str | None = None) -> dict:
    """One episode (reset with ``seed``, one grasp); returns its record.

    With ``image`` and a failure, ``record["_image_png"]`` holds a diagnosis picture (the camera
    view with the grasp drawn in, beside the robot at the end of the attempt). With ``export``, the
    reset's observation is written there in the NOCS layout (:func:`grasp_env.exchange.export_episode`).
    """
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    if export:
        from grasp_env.exchange import export_episode

        export_episode(export, category, seed, obs, info)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    action, meta = policy.act(obs, info)
    errors = episode_errors(category, meta, info)
    obs_after, _, _, _, info_after = env.step(action)
    wall = time.perf_counter() - t0
    rec = {
        "category": category, "seed": int(seed), "success": bool(info_after["success"]),
        "failure_reason": info_after["failure_reason"], "lift_height_m": float(info_after["lift_height_m"]),
        "planner": meta.get("planner"), "template": meta.get("template"),
        "physics_error": bool(info_after["physics_error"]), "wall_s": wall,
        **errors, **dict(policy_kwargs or {}),
    }
    if "estimator_error" in meta:
        rec["estimator_error"] = meta["estimator_error"]
    if "detection" in meta:  # masks="detect": what the detector gave the policy
        d = meta["detection"]
        rec.update(detection=d.get("outcome"), detection_iou=d.get("iou"), detection_score=d.get("score"),
                   detections_of_class=d.get("n_of_class"))
    if image and not rec["success"]:
        rec["_image_png"] = failure_image(obs, action, env.render() if env.render_mode else None, rec)
    return rec


def failure_image(obs: dict, action: np.ndarray, robot_view: np.ndarray | None, rec: dict) -> bytes:
    """PNG: the camera image with the grasp (fingers, approach) projected, beside the robot's view."""
    import cv2

    from grasp_env.frames import world_to_camera_points
    from grasp_env.robot import quat_to_matrix

    rgb = np.ascontiguousarray(obs["rgb"]).copy()
    R = quat_to_matrix(action[3:7])
    pos, half = np.asarray(action[:3], dtype=np.float64), float(action[7]) / 2
    pts_w = np.array([pos, pos + half * R[:, 1], pos - half * R[:, 1], pos - 0.08 * R[:, 2]])
    pts_c = world_to_camera_points(pts_w, obs["camera_pose"])
    uv = pts_c[:, :2] / np.maximum(pts_c[:, 2:3], 1e-6) * [obs["K"][0, 0], obs["K"][1, 1]] + obs["K"][:2, 2]
    uv = np.round(uv).astype(int)
    for k in (1, 2):
        cv2.line(rgb, tuple(uv[0]), tuple(uv[k]), (255, 0, 0), 2)
        cv2.circle(rgb, tuple(uv[k]), 4, (255, 255, 0), -1)
    cv2.line(rgb, tuple(uv[3]), tuple(uv[0]), (0, 255, 0), 2)
    if "target_pixel" in obs:
        cv2.drawMarker(rgb, tuple(int(v) for v in obs["target_pixel"]), (255, 0, 255), cv2.MARKER_CROSS, 10, 2)
    panels = [rgb]
    if robot_view is not None:  # the third-person view, scaled to the camera image's height
        view = np.asarray(robot_view, dtype=np.uint8)
        w = max(1, round(view.shape[1] * rgb.shape[0] / view.shape[0]))
        panels.append(cv2.resize(view, (w, rgb.shape[0]), interpolation=cv2.INTER_AREA))
    img = np.concatenate(panels, axis=1)
    text = f"{rec['category']} seed {rec['seed']}: {rec['failure_reason']} ({rec['template']}, planner {rec['planner']})"
    cv2.putText(img, text, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    return buf.tobytes()


class _EpisodeRunner:
    """Environments (one per category) and one policy, built on first use, in one process."""

    def __init__(self, cfg: RolloutConfig, policy_kwargs: dict):
        self.cfg, self.policy_kwargs = cfg, policy_kwargs
        self.envs: dict = {}
        self.policy = None

    def __call__(self, task: tuple[str, int]) -> dict:
        category, seed = task
        if category not in self.envs:
            self.envs[category] = make_env(self.cfg, category)
        if self.policy is None:
            self.policy = build_policy(self.cfg, self.policy_kwargs)
        return run_episode(self.envs[category], self.policy, category, seed, self.policy_kwargs,
                           image=self.cfg.failure_images > 0, export=self.cfg.export)

    def close(self):
        if self.policy is not None:
            self.policy.close()
        for env in self.envs.values():
            env.close()
        self.envs, self.policy = {}, None


_RUNNER: _EpisodeRunner | None = None


def _worker_init(cfg: RolloutConfig, policy_kwargs: dict) -> None:
    global _RUNNER
    import torch

    torch.set_num_threads(1)  # one core a worker; the same arithmetic in every process
    _RUNNER = _EpisodeRunner(cfg, policy_kwargs)


def _worker_run(task):
    return _RUNNER(task)


def run_episodes(cfg: RolloutConfig, policy_kwargs: dict | None = None, log=print) -> list[dict]:
    """Run ``cfg.episodes`` episodes per category in ``cfg.workers`` processes; records in
    (category, seed) order, the same for any worker count."""
    policy_kwargs = dict(policy_kwargs or {})
    tasks = [(cat, cfg.seed + i) for cat in cfg.categories for i in range(cfg.episodes)]

    def report(rec):
        log(f"{rec['category']} seed={rec['seed']} success={rec['success']} reason={rec['failure_reason']} "
            f"planner={rec['planner']} template={rec['template']} ({rec['wall_s']:.1f} s)")
        return rec

    if cfg.workers <= 1:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        runner = _EpisodeRunner(cfg, policy_kwargs)
        try:
            return [report(runner(t)) for t in tasks]
        finally:
            runner.close()
            torch.set_num_threads(threads)
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(cfg.workers, initializer=_worker_init, initargs=(cfg, policy_kwargs)) as pool:
        return [report(r) for r in pool.imap(_worker_run, tasks, chunksize=1)]


# ---- summaries --------------------------------------------------------------------------------

def failure_table(records: list[dict]) -> list[dict]:
    """Failures counted by (category, reason, template, planner verdict), most frequent first."""
    counts = collections.Counter((r["category"], r["failure_reason"], str(r["template"]), str(r["planner"]))
                                 for r in records if not r["success"])
    rows = [{"category": c, "reason": reason, "template": tpl, "planner": pl, "count": n}
            for (c, reason, tpl, pl), n in counts.items()]
    return sorted(rows, key=lambda r: (-r["count"], r["category"], r["reason"], r["template"]))


def failure_table_markdown(rows: list[dict]) -> str:
    lines = ["| category | reason | template | planner | count |", "|---|---|---|---|---|"]
    lines += [f"| {r['category']} | {r['reason']} | {r['template']} | {r['planner']} | {r['count']} |" for r in rows]
    return "\n".join(lines) + "\n"


def detection_table(records: list[dict]) -> dict:
    """``masks="detect"`` episodes by detection outcome (``grasp_env.policies.DETECTION_OUTCOMES``):
    per category, the episodes and the failed ones of each outcome; a failure with an outcome
    not in ``DETECTION_OK`` is a detection failure."""
    from grasp_env.policies import DETECTION_OK, DETECTION_OUTCOMES

    rows = {}
    for c in sorted({r["category"] for r in records}):
        rs = [r for r in records if r["category"] == c and "detection" in r]
        rows[c] = {"episodes": {k: sum(r["detection"] == k for r in rs) for k in DETECTION_OUTCOMES},
                   "failures": {k: sum(r["detection"] == k and not r["success"] for r in rs)
                                for k in DETECTION_OUTCOMES}}
        rows[c]["detection_failures"] = sum(v for k, v in rows[c]["failures"].items() if k not in DETECTION_OK)
    return rows


def detection_table_markdown(table: dict) -> str:
    """Failures by detection outcome, one row per category (episodes with that outcome in brackets)."""
    from grasp_env.policies import DETECTION_OUTCOMES

    lines = ["| category | " + " | ".join(DETECTION_OUTCOMES) + " | detection failures |",
             "|---|" + "---|" * (len(DETECTION_OUTCOMES) + 1)]
    for c, row in table.items():
        cells = [f"{row['failures'][k]} ({row['episodes'][k]})" for k in DETECTION_OUTCOMES]
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {row['detection_failures']} |")
    return "\n".join(lines) + "\n"


def summarise(records: list[dict]) -> dict:
    """Success overall and per category (Wilson 95 %), failure reasons and table, planner verdicts,
    median pose errors per category and the median episode time."""
    by_cat = collections.defaultdict(list)
    for r in records:
        by_cat[r["category"]].append(r)
    out = rate(sum(r["success"] for r in records), len(records))
    out["per_category"] = {c: rate(sum(r["success"] for r in rs), len(rs)) for c, rs in by_cat.items()}
    reasons = collections.Counter(r["failure_reason"] for r in records if not r["success"])
    out["failure_reasons"] = {k: reasons.get(k, 0) for k in FAILURE_REASONS}
    out["failure_table"] = failure_table(records)
    out["planner_verdicts"] = dict(collections.Counter(str(r["planner"]) for r in records))
    if any("detection" in r for r in records):
        out["detection"] = detection_table(records)
    out["median_episode_s"] = float(np.median([r["wall_s"] for r in records])) if records else None
    if any("estimator_error" in r for r in records):
        out["estimator_errors"] = sum("estimator_error" in r for r in records)
    keys = [k for k in ("rot_err_deg", "trans_err_cm", "size_err", "est_rot_err_deg", "est_trans_err_cm",
                        "est_size_err") if any(k in r for r in records)]
    if keys:
        out["median_pose_errors"] = {
            c: {k: float(np.median([r[k] for r in rs if k in r])) for k in keys if any(k in r for r in rs)}
            for c, rs in by_cat.items()}
    return out


def run_sweep(cfg: RolloutConfig, log=print) -> tuple[dict, list[dict]]:
    """Success against rotation error (translation 0, about ``cfg.noise_axis``) and against
    translation error (rotation 0), every category at every point; the zero-error point is run
    once and shared by both curves. Returns (sweep, records)."""
    sweep = {"rotation": [], "translation": []}
    records, done = [], {}
    for key, values in (("rotation", cfg.sweep_rot_deg), ("translation", cfg.sweep_trans_cm)):
        for v in values:
            kw = {"noise_rot_deg": float(v) if key == "rotation" else 0.0,
                  "noise_trans_cm": float(v) if key == "translation" else 0.0, "noise_size_frac": cfg.noise_size,
                  "noise_axis": cfg.noise_axis}
            point = (kw["noise_rot_deg"], kw["noise_trans_cm"])
            if point not in done:
                done[point] = run_episodes(cfg, kw, log)
                records += done[point]
            s = summarise(done[point])
            sweep[key].append({"error": float(v), **{k: s[k] for k in ("success_rate", "ci95", "episodes")},
                               "per_category": s["per_category"], "failure_reasons": s["failure_reasons"]})
    return sweep, records


# ---- output -----------------------------------------------------------------------------------

def plot_success(summary: dict, path: Path, title: str) -> None:
    """Bar chart of success per category and overall, with the 95 % intervals."""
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
    atomic_savefig(path, fig, bbox_inches="tight")
    plt.close(fig)


def plot_sweep(sweep: dict, path: Path, title: str) -> None:
    """Success against rotation and translation error, all categories pooled, 95 % bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for ax, key, label in ((axes[0], "rotation", "rotation error (deg)"),
                           (axes[1], "translation", "translation error (cm)")):
        pts = sweep[key]
        x = [pt["error"] for pt in pts]
        y = [pt["success_rate"] for pt in pts]
        lo = [pt["ci95"][0] for pt in pts]
        hi = [pt["ci95"][1] for pt in pts]
        for cat in pts[0].get("per_category", {}):
            ax.plot(x, [pt["per_category"][cat]["success_rate"] for pt in pts], "-", lw=0.8, alpha=0.6, label=cat)
        ax.errorbar(x, y, yerr=np.maximum([np.subtract(y, lo), np.subtract(hi, y)], 0), fmt="ko-", capsize=3,
                    lw=2, label="all (95 % CI)")
        ax.set_xlabel(label)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("grasp success")
    axes[1].legend(fontsize=7, loc="lower left")
    fig.suptitle(title)
    atomic_savefig(path, fig, bbox_inches="tight")
    plt.close(fig)


#: How :func:`write_failure_images` names a picture: ``<category>_seed<N>_<reason>.png``.
FAILURE_IMAGE_RE = re.compile(r"^[a-z]+_seed\d+_[a-z]+\.png$")


def remove_failure_images(folder: Path) -> list[str]:
    """Remove the failure pictures an earlier run wrote into ``folder`` (only files named as
    :func:`write_failure_images` names them); returns their names."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    gone = sorted(f.name for f in folder.iterdir() if f.is_file() and FAILURE_IMAGE_RE.match(f.name))
    for name in gone:
        (folder / name).unlink()
    return gone


def write_failure_images(records: list[dict], folder: Path, per_category: int) -> list[str]:
    """Write the first ``per_category`` failure images of each category (seed order); the image
    bytes are removed from the records. Returns the written names."""
    written, counts = [], collections.Counter()
    for r in records:
        png = r.pop("_image_png", None)
        if png is None or counts[r["category"]] >= per_category:
            continue
        counts[r["category"]] += 1
        name = f"{r['category']}_seed{r['seed']}_{r['failure_reason']}.png"
        atomic_write_bytes(folder / name, png)
        written.append(name)
    return written


# ---- soak ---------------------------------------------------------------------------------------

def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _pybullet_census(client: int) -> tuple[int, int]:
    """(bodies, next collision-shape id) of a pybullet client. pybullet never frees a collision
    shape, so the id counts every shape the client ever made (this probe included)."""
    import pybullet as p

    return p.getNumBodies(physicsClientId=client), int(
        p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=client))


def soak(env, policy, episodes: int, seed: int = 0, warmup: int = 5, log=None) -> dict:
    """Run ``episodes`` episodes (reset + act + step) in one environment and report memory and
    pybullet resources (an environment with a ``render_mode`` renders each episode's end): RSS after ``warmup`` episodes and at the end (MB); per pybullet client
    (the environment's, its target check's, the policy's planner) the most bodies and the highest
    collision-shape id seen after any episode, and for the environment the bodies it should hold
    (table, robot, objects) against those it holds."""
    unwrapped = env.unwrapped

    def clients():
        out = {"env": unwrapped.physics_client}
        if unwrapped.target_planner is not None:
            out["env_target_check"] = unwrapped.target_planner.physics_client
        if getattr(policy, "planner", None) is not None:
            out["policy_planner"] = policy.planner.physics_client
        return out

    rss_after_warmup, t0 = None, time.perf_counter()
    most = collections.defaultdict(lambda: (0, 0))
    extra_bodies = 0
    category = unwrapped.scene_config.categories[0]
    for i in range(episodes):
        run_episode(env, policy, category, seed + i)
        if env.render_mode is not None:  # the view a watching user gets (pybullet's renderer)
            env.render()
        for k, c in clients().items():
            census = _pybullet_census(c)
            most[k] = (max(most[k][0], census[0]), max(most[k][1], census[1]))
            if k == "env":
                extra_bodies = max(extra_bodies, census[0] - (2 + len(unwrapped.scene.objects)))
        if i + 1 == min(warmup, episodes):
            rss_after_warmup = _rss_mb()
        if log and (i + 1) % 50 == 0:
            log(f"soak: {i + 1}/{episodes} episodes, RSS {_rss_mb():.1f} MB, pybullet {dict(most)}")
    rss_end = _rss_mb()
    return {"episodes": episodes, "rss_after_warmup_mb": rss_after_warmup, "rss_end_mb": rss_end,
            "rss_growth_mb": rss_end - rss_after_warmup, "wall_s": time.perf_counter() - t0,
            "env_bodies_beyond_scene": extra_bodies,
            "max_bodies_and_shape_id": {k: list(v) for k, v in most.items()}}
