"""Roll out a grasp policy in ``grasp_env/CategoryGrasp-v0`` and summarise grasp success.

    python scripts/rollout.py --policy gt --episodes 24 --seed 0 --out out/grasp_gt --workers 2
    python scripts/rollout.py --policy ssp --episodes 24 --out out/grasp_ssp            # the shipped checkpoint
    python scripts/rollout.py --policy ssp --masks segment --episodes 24 --out out/grasp_ssp_seg
    python scripts/rollout.py --policy ssp --masks detect --episodes 24 --out out/grasp_ssp_det  # category only
    python scripts/rollout.py --policy ssp --refine icp --episodes 24 --out out/grasp_ssp_icp
    python scripts/rollout.py --policy ssp --no-rotation-search --episodes 24 --out out/grasp_ssp_no_rs  # the search is on by default
    python scripts/rollout.py --policy ssp --resamples 4 --episodes 24 --out out/grasp_ssp_r4  # 4 draws averaged
    python scripts/rollout.py --policy heuristic --masks segment --episodes 24 --out out/grasp_heur_seg
    python scripts/rollout.py --policy noisy --noise-rot 10 --noise-trans 1 --episodes 10 --out out/n
    python scripts/rollout.py --policy noisy --sweep --noise-axis z --episodes 20 --out out/sweep
    python scripts/rollout.py --policy ssp --depth exact --episodes 24 --out out/grasp_ssp_exact    # exact depth
    python scripts/rollout.py --policy ssp --target-in-view --episodes 24 --out out/grasp_ssp_view  # targets never cut off
    python scripts/rollout.py --policy estimator --estimator my_module:estimate --episodes 24 --out out/grasp_mine
    python scripts/rollout.py --policy gt --export out/frames --episodes 24 --out out/grasp_gt  # frames to replay
    python scripts/rollout.py --policy replay --poses out/poses --episodes 24 --out out/grasp_replay

``--episodes`` episodes per category (episode i of a category uses seed S + i, so every policy sees
the same scenes; results are identical for any ``--workers``). ``--masks segment`` takes the
target's mask from the depth image (``ssp_pose.detect``) and the observation's ``target_pixel``
instead of the simulator; ``--masks detect`` takes only the target's category: the detector
(``ssp_pose.detect``, the shipped one) finds that category's highest-scoring instance, the
environment's category task counts lifting any object of the category as success, and each
episode records how the chosen mask relates to the simulator's (``detection``: ok,
other_instance, none_detected, wrong_class, background, bad_mask); summary.json's ``detection``
and ``OUT/failures.md`` count the detection failures. Writes ``OUT/summary.json`` (success overall and per category with
Wilson 95 % intervals, failure reasons, the failure table category x reason x template, planner
verdicts, median pose errors, the median episode time, the config), ``OUT/episodes.jsonl``,
``OUT/failures.md``, up to ``--failure-images`` pictures a category of failed grasps in
``OUT/failures/``, and a plot (``OUT/success.png``, or ``OUT/sweep.png`` with ``--sweep``). Nothing
is written until every episode has run. ``--depth exact`` gives the policies the exact rendered depth
instead of the sensor-like depth (the default). ``--target-in-view`` draws each episode's camera until
the target is not cut off by the image border (the env's ``target_in_view``; other scenes and cameras
than the default's where the first camera cut it off).

Any pose estimator (:mod:`grasp_env.exchange` has the contract): ``--policy estimator --estimator
MODULE:NAME`` calls ``NAME(rgb, depth_m, K, mask, category)`` of module ``MODULE`` (importable: on
``PYTHONPATH``) for each target; an error it raises is the episode's ``estimator_error`` (the
point-cloud heuristic grasps instead). ``--export DIR`` writes every episode's observation in the
NOCS layout (``DIR/<category>_<seed>/0000_color.png`` ...); ``--policy replay --poses DIR`` grasps
with poses computed elsewhere from them (``DIR/<category>_<seed>/poses.json`` as
``scripts/predict.py`` writes it, or a NOCS / SPD results pickle). Each episode records the errors
of the pose it planned on against the ground truth (``rot_err_deg`` the NOCS way for symmetric
classes, ``trans_err_cm``, ``size_err``). The logic lives in :mod:`grasp_env.benchmark`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from grasp_env import benchmark  # noqa: E402
from grasp_env.policies import MASK_SOURCES, NOISE_AXES, POLICIES, REFINE_MODES  # noqa: E402
from simdata import categories  # noqa: E402
from simdata.utils.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from simdata.utils.checks import check_workers  # noqa: E402
from simdata.utils.cli import OneLineParser, fail, first_line, image_size  # noqa: E402


def _positive_int(name, lo=1):
    def parse(v):
        try:
            n = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {v!r}") from None
        if n < lo:
            raise argparse.ArgumentTypeError(f"{name} must be >= {lo}, got {n}")
        return n
    return parse


def _finite(name, lo=0.0):
    def parse(v):
        try:
            x = float(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {v!r}") from None
        if not (x == x) or x in (float("inf"), float("-inf")) or x < lo:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= {lo}, got {v!r}")
        return x
    return parse


def _check_out(ap, out: str, flag: str = "--out") -> None:
    """``flag`` (--out, --export) must be a writable folder, or one that can be made (its nearest
    existing parent a writable folder); checked before any episode runs, and nothing is created yet."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        ap.error(f"{flag} {out}: exists and is not a folder")
    probe_dir = path
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        ap.error(f"{flag} {out}: {probe_dir} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=probe_dir, prefix=".probe_")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        ap.error(f"{flag} {out}: not writable ({e.strerror or e})")


def _check_device(ap, device: str) -> None:
    """--device must name a torch device this machine has (the Predictor's own check), cpu or cuda."""
    from ssp_pose.infer import check_device

    try:
        dev = check_device(device)
    except ValueError as e:
        ap.error(f"--{e}")
    if dev.type not in ("cpu", "cuda"):
        ap.error(f"--device {device}: expected cpu or cuda[:N]")


def parse_args(argv=None) -> benchmark.RolloutConfig:
    return _parse(argv)[0]


def _parse(argv=None) -> tuple[benchmark.RolloutConfig, argparse.Namespace]:
    """The run's config and the parsed arguments (``--quiet``, which the config does not hold)."""
    ap = OneLineParser(description=__doc__.split("\n\n")[0], error_prefix="rollout.py: ", hint="")
    ap.add_argument("--policy", required=True, choices=POLICIES)
    ap.add_argument("--episodes", type=_positive_int("--episodes"), default=10, help="episodes per category")
    ap.add_argument("--seed", type=_positive_int("--seed", lo=0), default=0,
                    help="episode i of a category uses seed SEED + i (>= 0)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--checkpoint", default=None, help="ssp policy: checkpoint (default: the shipped one)")
    ap.add_argument("--categories", default=",".join(categories.NAMES))
    ap.add_argument("--masks", default="gt", choices=MASK_SOURCES,
                    help="ssp / heuristic: the simulator's masks, segment (depth only + target pixel) or "
                         "detect (the detector; the category only)")
    ap.add_argument("--workers", type=_positive_int("--workers"), default=1, help="parallel processes")
    ap.add_argument("--noise-rot", type=_finite("--noise-rot"), default=0.0, help="degrees")
    ap.add_argument("--noise-trans", type=_finite("--noise-trans"), default=0.0, help="cm")
    ap.add_argument("--noise-size", type=_finite("--noise-size"), default=0.0, help="fraction, < 1")
    ap.add_argument("--noise-axis", default="random", choices=NOISE_AXES,
                    help="noisy policy: rotate about a random axis or the object's x, y or z")
    ap.add_argument("--sweep", action="store_true", help="success against rotation / translation error")
    ap.add_argument("--sweep-rot", default=",".join(f"{v:g}" for v in benchmark.SWEEP_ROT_DEG),
                    help="sweep: rotation errors (degrees)")
    ap.add_argument("--sweep-trans", default=",".join(f"{v:g}" for v in benchmark.SWEEP_TRANS_CM),
                    help="sweep: translation errors (cm)")
    ap.add_argument("--num-objects", default="1,3", help="min,max objects per scene")
    ap.add_argument("--image-size", type=image_size, default="640x480", help="WxH")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--failure-images", type=int, default=3, help="failure pictures saved per category")
    ap.add_argument("--rotation-search", action=argparse.BooleanOptionalAction, default=None,
                    help="ssp policy: search the rotation of unsure estimates (ssp_pose.search; ours, not the "
                         "paper's); default: the Predictor's (on); --no-rotation-search: off")
    ap.add_argument("--resamples", type=int, default=1, metavar="K",
                    help="ssp policy: average K point draws per instance (ssp_pose.ensemble; ours, not the "
                         "paper's; default 1)")
    ap.add_argument("--refine", default=None, choices=REFINE_MODES,
                    help="ssp policy: refine the estimate on the depth image before planning "
                         "(icp, the default: the Predictor's refinement, ssp_pose.refine; none: the network alone)")
    ap.add_argument("--depth", default="sensor", choices=("sensor", "exact"),
                    help="the camera's depth: as an RGB-D sensor measures it (simdata.noise, the noise "
                         "of the training data; default) or the exact rendered depth")
    ap.add_argument("--target-in-view", action="store_true",
                    help="resample the camera until the target is not cut off by the image border "
                         "(the env's target_in_view; default: as the camera frames the scene)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar (there is none either when the output is not a terminal)")
    ap.add_argument("--estimator", default=None, metavar="MODULE:NAME",
                    help="estimator policy: the callable f(rgb, depth_m, K, mask, category) -> "
                         "{R, t_m, size_m} (grasp_env.exchange)")
    ap.add_argument("--poses", default=None, metavar="DIR",
                    help="replay policy: DIR/<category>_<seed>/poses.json or a NOCS / SPD results pickle")
    ap.add_argument("--export", default=None, metavar="DIR",
                    help="write each episode's observation in the NOCS layout to DIR/<category>_<seed>/")
    a = ap.parse_args(argv)
    cats = tuple(c for c in a.categories.split(",") if c)
    if not cats:
        ap.error("--categories: no category given")
    for c in cats:
        if c not in categories.NAMES:
            ap.error(f"--categories: unknown category {c!r}; known: {list(categories.NAMES)}")
    if len(set(cats)) != len(cats):
        twice = sorted({c for c in cats if cats.count(c) > 1})
        ap.error(f"--categories: {', '.join(twice)} given twice (its episodes would be counted twice)")
    if a.sweep and a.policy != "noisy":
        ap.error("--sweep needs --policy noisy")
    if a.refine is not None and a.policy != "ssp":
        ap.error("--refine applies to --policy ssp only")
    if a.rotation_search is not None and a.policy != "ssp":
        ap.error("--rotation-search applies to --policy ssp only")
    if a.resamples < 1:
        ap.error(f"--resamples must be at least 1, got {a.resamples}")
    if a.resamples != 1 and a.policy != "ssp":
        ap.error("--resamples applies to --policy ssp only")
    if a.masks != "gt" and a.policy not in ("ssp", "heuristic", "estimator", "replay"):
        ap.error(f"--masks {a.masks} applies to --policy ssp, heuristic, estimator and replay only")
    if (a.estimator is not None) != (a.policy == "estimator"):
        ap.error("--policy estimator needs --estimator MODULE:NAME" if a.policy == "estimator"
                 else "--estimator applies to --policy estimator only")
    if a.estimator is not None:
        from grasp_env.exchange import load_estimator

        try:
            load_estimator(a.estimator)
        except ValueError as e:
            ap.error(first_line(e))
    if (a.poses is not None) != (a.policy == "replay"):
        ap.error("--policy replay needs --poses DIR" if a.policy == "replay"
                 else "--poses applies to --policy replay only")
    if a.poses is not None and not Path(a.poses).is_dir():
        ap.error(f"--poses {a.poses}: no such folder")
    sweep_pts = []
    for name, text in (("--sweep-rot", a.sweep_rot), ("--sweep-trans", a.sweep_trans)):
        try:
            vals = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            ap.error(f"{name} must be comma-separated numbers, got {text!r}")
        if not vals or any(not (v >= 0 and v < 1e3) for v in vals):
            ap.error(f"{name} must be non-negative numbers, got {text!r}")
        sweep_pts.append(vals)
    if a.noise_size >= 1:
        ap.error(f"--noise-size must be < 1, got {a.noise_size}")
    if not 0 <= a.noise_rot <= 180:
        ap.error(f"--noise-rot must be degrees in [0, 180], got {a.noise_rot:g}")
    if not 0 <= a.noise_trans < 1e3:
        ap.error(f"--noise-trans must be centimetres in [0, 1000), got {a.noise_trans:g}")
    try:
        check_workers(a.workers, "--workers")
    except ValueError as e:
        ap.error(str(e))
    if a.failure_images < 0:
        ap.error(f"--failure-images must be >= 0, got {a.failure_images}")
    try:
        lo, hi = (int(v) for v in a.num_objects.split(","))
    except ValueError:
        ap.error(f"--num-objects must be MIN,MAX, got {a.num_objects!r}")
    if not 1 <= lo <= hi <= 6:
        ap.error(f"--num-objects must be MIN,MAX with 1 <= MIN <= MAX <= 6, got {a.num_objects!r}")
    w, h = a.image_size
    if a.policy == "ssp":
        if a.checkpoint is None:
            from ssp_pose.infer import SHIPPED_CHECKPOINT

            a.checkpoint = str(SHIPPED_CHECKPOINT)
        if not Path(a.checkpoint).is_file():
            ap.error(f"--checkpoint {a.checkpoint}: no such file")
    if a.policy == "ssp":
        _check_device(ap, a.device)
    _check_out(ap, a.out)
    if a.export is not None:
        _check_out(ap, a.export, "--export")
    cfg = benchmark.RolloutConfig(
        a.policy, a.episodes, a.seed, a.out, cats, a.checkpoint, a.noise_rot, a.noise_trans, a.noise_size, a.sweep,
        (lo, hi), w, h, a.device, a.refine or benchmark.RolloutConfig.refine, a.masks, a.workers, a.failure_images,
        a.noise_axis if a.policy == "noisy" else "random", sweep_pts[0], sweep_pts[1], a.depth == "sensor",
        a.rotation_search, a.resamples, a.target_in_view, a.estimator, a.poses, a.export)
    return cfg, a


def _check_policy(cfg: benchmark.RolloutConfig) -> None:
    """Build (and drop) the policy once, so a bad checkpoint fails before any episode runs."""
    try:
        benchmark.build_policy(cfg, {}).close()
    except Exception as e:  # whatever a broken checkpoint raises, the user gets one line
        what = f"--checkpoint {cfg.checkpoint}" if cfg.checkpoint else f"--policy {cfg.policy}"
        sys.exit(fail(f"{what}: cannot load ({type(e).__name__}: {first_line(e)})", prefix="rollout.py: "))


def _progress(cfg: benchmark.RolloutConfig, quiet: bool):
    """A tqdm bar over the run's episodes (off with ``quiet`` or when the output is not a terminal) and
    the per-episode log that advances it."""
    from tqdm import tqdm

    points = len({(float(v), 0.0) for v in cfg.sweep_rot_deg} | {(0.0, float(v)) for v in cfg.sweep_trans_cm}) \
        if cfg.sweep else 1
    bar = tqdm(total=points * cfg.episodes * len(cfg.categories), unit="episode", desc="episodes",
               disable=True if quiet else None, dynamic_ncols=True)

    def log(message: str) -> None:
        tqdm.write(message)
        bar.update(1)

    return bar, log


def main(argv=None) -> dict:
    """Run the episodes, write OUT, print the summary; returns the summary (:func:`cli` for the
    console script)."""
    cfg, args = _parse(argv)
    out = Path(cfg.out)
    print("config:", json.dumps(dataclasses.asdict(cfg)))
    if cfg.policy in ("ssp", "estimator", "replay"):
        _check_policy(cfg)
    out.mkdir(parents=True, exist_ok=True)  # after every check: a refused run leaves nothing behind
    bar, log = _progress(cfg, args.quiet)
    with bar:
        if cfg.sweep:
            sweep, records = benchmark.run_sweep(cfg, log=log)
            summary = {"config": dataclasses.asdict(cfg), "sweep": sweep, **benchmark.summarise(records)}
        else:
            kw = {"noise_rot_deg": cfg.noise_rot, "noise_trans_cm": cfg.noise_trans,
                  "noise_size_frac": cfg.noise_size, "noise_axis": cfg.noise_axis} if cfg.policy == "noisy" else {}
            records = benchmark.run_episodes(cfg, kw, log=log)
            summary = {"config": dataclasses.asdict(cfg), **benchmark.summarise(records)}
    benchmark.remove_failure_images(out / "failures")  # an earlier run's, which this summary would not list
    if cfg.failure_images:
        (out / "failures").mkdir(exist_ok=True)
    summary["failure_images"] = benchmark.write_failure_images(records, out / "failures", cfg.failure_images)
    atomic_write_text(out / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    atomic_write_text(out / "failures.md", benchmark.failure_table_markdown(summary["failure_table"])
                      + ("\nBy detection outcome: failures (episodes)\n\n"
                         + benchmark.detection_table_markdown(summary["detection"]) if "detection" in summary else ""))
    (out / ("success.png" if cfg.sweep else "sweep.png")).unlink(missing_ok=True)  # the other mode's plot
    if cfg.sweep:
        benchmark.plot_sweep(summary["sweep"], out / "sweep.png",
                             f"noisy GT poses ({cfg.noise_axis} axis), {', '.join(cfg.categories)}")
    else:
        benchmark.plot_success(summary, out / "success.png", f"policy {cfg.policy}, masks {cfg.masks}" +
                               (f", refine {cfg.refine}" if cfg.refine != "none" else "") +
                               (", no rotation search" if cfg.rotation_search is False and cfg.policy == "ssp" else "") +
                               (f", {cfg.resamples} point draws" if cfg.resamples > 1 else "") +
                               (", target in view" if cfg.target_in_view else ""))
    atomic_write_json(out / "summary.json", summary, indent=2)
    print(json.dumps({k: summary[k] for k in ("success_rate", "ci95", "failure_reasons", "median_episode_s")}))
    for c, s in summary["per_category"].items():
        print(f"  {c:7s} {s['success_rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] n={s['episodes']}")
    print(benchmark.failure_table_markdown(summary["failure_table"]), end="")
    if "detection" in summary:
        print(benchmark.detection_table_markdown(summary["detection"]), end="")
    return summary


def cli(argv=None) -> int:
    """The console script ``ssp-rollout``: :func:`main`, exit status 0."""
    main(argv)
    return 0


if __name__ == "__main__":
    main()
