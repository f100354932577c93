"""SSP-Pose training loop: Ranger, flat + cosine schedule, logging, checkpoints, exact resume, DDP.

The schedule is the paper's (Sec. IV) as GPV-Pose implements it (``engine/train.py``): an epoch is
``train.steps_per_epoch`` (1000) batches of ``train.batch_size`` (32) instances drawn from the
training set, 150 epochs, learning rate ``train.lr`` flat until ``train.anneal_start`` (72 %) of
the steps, then a half cosine (:meth:`~ssp_pose.config.TrainConfig.lr_factor`). The optimiser is
Ranger (RAdam + Lookahead) from ``pytorch_optimizer``. Gradient-norm clipping at
``train.grad_clip`` (5) is **not in the SSP-Pose paper**; it is GPV-Pose's
(``torch.nn.utils.clip_grad_norm_(..., 5)`` in its ``engine/train.py``), kept here.

Data: every instance of every frame of ``ROOT/CAMERA/train`` (our generator's output or the public
SPD-prepared CAMERA25), optionally mixed with a second root (public REAL275, source ``"Real"``)
at a fixed ratio by :class:`ssp_pose.data.dataset.MixedSampler` (GPV-Pose: CAMERA : Real = 3 : 1).
A root may also be a training pack (:mod:`ssp_pose.data.pack`, ``scripts/pack_data.py``: the same samples
without the images, for a machine that cannot hold or make the frames): GT masks and sensor depth
only, no mask morphology.

Reproducibility: the data of step ``s`` is a pure function of ``(seed, s)`` - the epoch
``s // steps_per_epoch`` fixes the sampler's order and the augmentation draws
(``PoseDataset.set_epoch``), the position ``s % steps_per_epoch`` the batch - so a resumed run
needs only the step to continue the data stream; the torch / numpy / Python RNG states (dropout)
and the optimiser state (incl. Lookahead's slow weights and step counter) are restored from the
checkpoint, and the continuation is bit-identical to an uninterrupted run (on the same hardware,
software and torch thread count: floating-point reductions depend on them). A single-process run
stopped by SIGINT / SIGTERM finishes its step and writes ``last.pt`` first.

Multi-GPU / multi-node: launch with ``torchrun``; each of the W processes takes every W-th
instance of each global batch (``train.batch_size`` is the *global* batch, so the paper's
schedule does not change with W), gradients are averaged by DistributedDataParallel, and only
rank 0 prints, logs and writes checkpoints (with every rank's RNG state).

Validation: with ``--val-data ROOT`` a fixed subset of that root's ``val`` split
(:class:`ssp_pose.validate.ValidationSet`) is scored with the NOCS protocol every ``--val-every``
steps; the figures join ``log.csv`` and ``curves.png``.

Run folder ``RUN_DIR``: ``config.yaml`` (the :class:`~ssp_pose.config.Config`), ``run.json`` (the
data options), ``log.csv`` (every loss term, the learning rate, the gradient norm and the
validation metrics), ``curves.png`` (loss and validation curves), ``last.pt`` (resume checkpoint,
written atomically), ``final.pt`` (``{"config", "model", "step", "total_steps"}``, read by the
inference loader), with ``--ema`` also ``final_ema.pt`` (the same, the averaged weights), ``tb/``
(TensorBoard, when installed).

The code is split as torchvision's detection references: this module orchestrates (options,
data, restore, DDP, checkpoints, signals); :mod:`ssp_pose.engine` holds the loop body (optimiser,
schedule, epoch batches, one step); :mod:`ssp_pose.train_log` the logging helpers;
:mod:`ssp_pose.checkpoint` checkpoint I/O; config loading is :func:`ssp_pose.config.load_config`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from ssp_pose.data.dataset import DEPTH_MODES, SOURCES, AugmentConfig, MixedSampler, PoseDataset
from ssp_pose.data.pack import PackDataset, is_pack, read_manifest
from simdata.prior import load_prior, subsample_prior
from simdata.utils.atomic import TMP_SUFFIX, atomic_write_json, atomic_write_text
from simdata.utils.checks import check_choice, check_fits_memory, check_integer
from simdata.utils.config import bounded, check_bounds
from simdata.utils.lock import exclusive_lock
from ssp_pose.checkpoint import (CHECKPOINT_VERSION, atomic_torch_save, config_diff, init_weights,
                                 load_resume, rng_state, set_rng_state)
from ssp_pose.config import Config, drop_removed_options, load_config, parse_ratio
from ssp_pose.engine import (EpochBatchSampler, build_ema, build_optimizer, epoch_loader,
                             learning_rate, to_device, train_step)
from ssp_pose.model import SSPPose
from ssp_pose.train_log import CsvLog, RunningMean, plot_curves, tensorboard_writer

__all__ = ["TrainOptions", "TrainResult", "train", "load_config", "parse_ratio", "build_optimizer",
           "learning_rate", "EpochBatchSampler", "subsample_prior", "build_datasets", "CHECKPOINT_VERSION"]

#: Sample ratio CAMERA : Real of GPV-Pose's ``CAMERA+Real`` training.
DEFAULT_RATIO = (3, 1)
#: The augmentation's default turn about the camera origin (GPV's ``defor_3D_rt``: 15 degrees).
DEFAULT_ROTATION_DEG = AugmentConfig().rotation_deg
#: Run options that change what is trained on; a resume must not change them.
_DATA_OPTIONS = ("data", "ratio", "real_source", "augment", "mask_mode", "depth", "prior")


# --------------------------------------------------------------------------------------------
# Options
@dataclass
class TrainOptions:
    """How to run a training (everything that is not a hyper-parameter of :class:`Config`).

    Args:
        data: dataset roots or training packs. The first is read as source ``"CAMERA"`` (our
            generator's output or an SPD-prepared CAMERA25 root), a second one as
            ``real_source`` (public REAL275).
        out: run folder.
        ratio: samples of each root per block (:class:`MixedSampler`); default 3 : 1 with two
            roots; must be None or ``(1,)`` with one.
        max_steps: stop once this many optimiser steps are done in total (the schedule still
            spans ``train.epochs * train.steps_per_epoch``); None = the whole schedule.
        resume: continue from ``out/last.pt``.
        init: start from the model weights of this checkpoint (``final.pt``/``last.pt`` of a run
            with the same model config) with a fresh optimiser and schedule: a warm restart.
        num_workers: DataLoader workers; None = ``train.num_workers``.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``.
        log_every: steps per row of ``log.csv`` (each row is the mean over those steps).
        ckpt_every: steps between checkpoints; None = ``train.steps_per_epoch``; 0 = only at the end.
        real_source: source name of the second root (``"Real"``, or ``"CAMERA"`` for a second
            CAMERA25-layout root).
        augment: FS-Net-style augmentation (:class:`ssp_pose.data.dataset.AugmentConfig` defaults).
        rotation_deg: the augmentation's turn about the camera origin (random axis), up to this
            many degrees (``AugmentConfig.rotation_deg``; default GPV's 15).
        mask_mode: ``"gt"`` or ``"perturbed"`` (detector-like masks) observed masks.
        depth: ``"noisy"`` (sensor depth), ``"clean"`` (our generator's noise-free depth) or
            ``"mixed"`` (half the draws clean, half sensor: robust to both). A ``"Real"`` second
            root always reads its sensor depth (public REAL275 has no other).
        prior: ``.npy`` (6, 1024, 3) category priors; None = ``simdata.prior.load_prior()``.
        progress: tqdm progress bar (rank 0).
        sync_bn: SyncBatchNorm across processes (CUDA only) in the heads; the encoder's
            :class:`~ssp_pose.gcn3d.StreamBatchNorm1d` keep per-process statistics.
        val_data: root of the validation subset (its ``val_split``), None = no validation.
        val_split, val_frames: the split and how many of its first frames to use.
        val_every: steps between validations (and at the last step); None = every checkpoint.
        ema: decay of an exponential moving average of the weights and batch-norm statistics
            (:func:`ssp_pose.engine.build_ema`; an option of ours, not the paper's), kept beside the
            trained model: ``last.pt`` carries it, ``final_ema.pt`` is written next to ``final.pt``
            and the validation scores it too (``ema_val_*`` columns); 0 = off.
    """

    data: Sequence[str | os.PathLike]
    out: str | os.PathLike
    ratio: Sequence[int] | None = None
    max_steps: int | None = bounded(None, lo=1, integer=True, optional=True)
    resume: bool = False
    init: str | os.PathLike | None = None
    num_workers: int | None = bounded(None, lo=0, hi=4 * (os.cpu_count() or 1), integer=True, optional=True)
    device: str = "auto"
    log_every: int = bounded(10, lo=1, integer=True)
    ckpt_every: int | None = bounded(None, lo=0, integer=True, optional=True)
    real_source: str = "Real"
    augment: bool = True
    rotation_deg: float = bounded(DEFAULT_ROTATION_DEG, lo=0.0, hi=180.0)
    mask_mode: str = "gt"
    depth: str = "noisy"
    prior: str | os.PathLike | None = None
    progress: bool = True
    sync_bn: bool = False
    val_data: str | os.PathLike | None = None
    val_split: str = "val"
    val_frames: int = bounded(60, lo=1, integer=True)
    val_every: int | None = bounded(None, lo=1, integer=True, optional=True)
    ema: float = bounded(0.0, lo=0.0, hi=1.0, hi_open=True)

    def __post_init__(self):
        check_bounds(self, flags=True)
        if isinstance(self.data, (str, os.PathLike)):
            self.data = [self.data]
        self.data = [str(d) for d in self.data]
        if not 1 <= len(self.data) <= 2:
            raise ValueError(f"--data: expected one or two dataset roots, got {len(self.data)}")
        for root in self.data:
            if not Path(root).is_dir():
                raise ValueError(f"--data {root}: not a directory")
        # Each pack's fingerprint, read once: run.json and every checkpoint record what was loaded.
        self._packs = {str(i): {k: m.get(k) for k in ("instances", "frames", "pool", "seed", "bytes")}
                       for i, m in ((i, read_manifest(p)) for i, p in enumerate(self.data) if is_pack(p))}
        if self.init is not None and not Path(self.init).is_file():
            raise ValueError(f"--init {self.init}: no such checkpoint file")
        if self.ratio is None:
            self.ratio = DEFAULT_RATIO if len(self.data) == 2 else (1,)
        self.ratio = tuple(self.ratio)
        if len(self.ratio) != len(self.data):
            raise ValueError(f"--ratio: expected {len(self.data)} positive integer(s), one per --data, "
                             f"got {self.ratio}")
        self.ratio = tuple(check_integer(r, "--ratio", lo=1) for r in self.ratio)
        check_choice(self.device, "--device", ("auto", "cpu", "cuda"))
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available")
        check_choice(self.real_source, "--real-source", SOURCES)
        check_choice(self.mask_mode, "--mask-mode", ("gt", "perturbed"))
        check_choice(self.depth, "--depth", DEPTH_MODES)
        if self.prior is not None:
            self.prior = str(self.prior)
            if not Path(self.prior).is_file():
                raise ValueError(f"--prior {self.prior}: file not found")
        self.out = str(self.out)
        if self.val_data is not None:
            self.val_data = str(self.val_data)
            if not (Path(self.val_data) / "CAMERA" / f"{self.val_split}_list.txt").is_file():
                raise ValueError(f"--val-data {self.val_data}: no CAMERA/{self.val_split}_list.txt")

    @property
    def sources(self) -> list[str]:
        return ["CAMERA"] + [self.real_source] * (len(self.data) - 1)

    def data_options(self) -> dict[str, Any]:
        """What a resumed run must match. An option at its default is left out, so that the record
        of a run that never set it equals that of a run started without it."""
        d = {k: getattr(self, k) for k in _DATA_OPTIONS}
        d["data"] = [str(Path(p).resolve()) for p in self.data]
        if self._packs:  # a pack rewritten in place differs
            d["packs"] = self._packs
        d["ratio"] = list(self.ratio)
        d["prior"] = None if self.prior is None else str(Path(self.prior).resolve())
        if self.init is not None:
            d["init"] = str(Path(self.init).resolve())
        if self.rotation_deg != DEFAULT_ROTATION_DEG:
            d["rotation_deg"] = float(self.rotation_deg)
        if self.ema:
            d["ema"] = float(self.ema)
        return d


# --------------------------------------------------------------------------------------------
# Data
def build_datasets(cfg: Config, options: TrainOptions) -> list[PoseDataset | PackDataset]:
    """One :class:`PoseDataset` (train split) per ``options.data`` root, or a
    :class:`ssp_pose.data.pack.PackDataset` where the root is a training pack."""
    try:
        prior = load_prior(options.prior)
    except FileNotFoundError as e:
        raise ValueError(str(e)) from None
    prior = subsample_prior(prior, cfg.model.n_prior_points)
    augment = AugmentConfig(rotation_deg=options.rotation_deg) if options.augment else None
    datasets = []
    for k, (root, source) in enumerate(zip(options.data, options.sources)):
        if is_pack(root):
            datasets.append(_pack_dataset(cfg, options, root, source, augment, prior, seed=cfg.train.seed + 7919 * k))
            continue
        list_file = Path(root) / source / "train_list.txt"
        if not list_file.is_file():
            raise ValueError(f"--data {root}: no {source}/train_list.txt (expected an SPD-prepared "
                             f"root with a {source} train split)")
        ds = PoseDataset(root, source=source, split="train", n_points=cfg.model.n_points,
                         augment=augment, mask_mode=options.mask_mode, prior=prior,
                         seed=cfg.train.seed + 7919 * k,
                         depth="noisy" if source == "Real" else options.depth)
        if len(ds) == 0:
            raise ValueError(f"--data {root}: the {source} train split has no object instances")
        datasets.append(ds)
    return datasets


def _pack_dataset(cfg: Config, options: TrainOptions, root: str, source: str,
                  augment: AugmentConfig | None, prior: np.ndarray, seed: int) -> PackDataset:
    """A training pack (``scripts/pack_data.py``) as a ``--data`` root: sensor depth and GT masks
    only, and no mask morphology (the pack holds no mask images)."""
    manifest = read_manifest(root)  # checked before the shards are decoded
    if manifest["source"] != source:
        raise ValueError(f"--data {root}: a pack of {manifest['source']} frames where {source} is expected")
    if options.mask_mode != "gt":
        raise ValueError(f"--data {root}: a pack holds ground-truth masks only; --mask-mode "
                         f"{options.mask_mode} needs the frames")
    if options.depth != "noisy" and source != "Real":
        raise ValueError(f"--data {root}: a pack holds the sensor depth only; --depth {options.depth} "
                         f"needs the frames")
    if manifest["pool"] < cfg.model.n_points:
        print(f"warning: --data {root}: pools of {manifest['pool']} pixels for {cfg.model.n_points} "
              f"points a sample: every draw repeats pixels", file=sys.stderr)
    ds = PackDataset(root, n_points=cfg.model.n_points, prior=prior, seed=seed,
                     augment=None if augment is None else dataclasses.replace(augment, mask_morph=False))
    if len(ds) == 0:
        raise ValueError(f"--data {root}: the pack has no object instances")
    return ds


# --------------------------------------------------------------------------------------------
# Distributed
@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def _init_distributed(use_cuda: bool) -> _Dist:
    """torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT) -> process group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    owns = False
    if not dist.is_initialized():
        if use_cuda:
            torch.cuda.set_device(local)
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
        owns = True
    return _Dist(rank, world, local, owns)


# --------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What :func:`train` returns (on every process): the step reached, the run folder, the
    last logged mean loss terms and the trained (unwrapped) model."""

    step: int
    run_dir: Path
    last_terms: dict[str, float] = field(default_factory=dict)
    model: torch.nn.Module | None = None


def train(cfg: Config, options: TrainOptions) -> TrainResult:
    """Train ``cfg`` on ``options.data`` into ``options.out`` (see the module docstring).

    Raises ValueError for bad input (missing data, a checkpoint in ``out`` without ``resume``,
    a resume with a different config or data, a batch not divisible by the processes).
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"cfg: expected a Config, got {type(cfg).__name__}")
    if not isinstance(options, TrainOptions):
        raise ValueError(f"options: expected TrainOptions, got {type(options).__name__}")
    check_fits_memory(cfg.model.step_memory_bytes(cfg.train.batch_size),
                      f"model.n_points={cfg.model.n_points}, model.n_prior_points={cfg.model.n_prior_points} at "
                      f"train.batch_size={cfg.train.batch_size} (a training step)")
    use_cuda = options.device == "cuda" or (options.device == "auto" and torch.cuda.is_available())
    dd = _init_distributed(use_cuda)
    try:
        with _claimed_run_dir(options, dd.rank == 0):
            return _train(cfg, options, dd, use_cuda)
    finally:
        if dd.owns_group and dist.is_initialized():
            dist.destroy_process_group()


#: What a run writes into its folder (and nothing else): a folder holding other files is not taken
#: over; :data:`RUN_MARKER` records that this trainer made it, :data:`RUN_LOCK` is its writer's lock.
RUN_FILES = ("config.yaml", "run.json", "log.csv", "curves.png", "last.pt", "final.pt", "final_ema.pt", "tb")
RUN_MARKER, RUN_LOCK = ".ssp_pose_run.json", ".lock"


def _stray_temporaries(run_dir: Path) -> list[Path]:
    """The atomic writers' temporaries (``.{name}.{random}.tmp``) of this run's own files that a
    killed run left behind."""
    return [f for name in RUN_FILES for f in run_dir.glob(f".{name}.*{TMP_SUFFIX}") if f.is_file()]


@contextlib.contextmanager
def _claimed_run_dir(options: TrainOptions, main: bool):
    """The run folder, held by this run alone (:func:`simdata.utils.lock.exclusive_lock`) from
    before its checks to the end: a second ``train`` on the same ``--out`` is refused at once.

    Refused before anything is written: an ``--out`` that is a file, and one holding files this
    trainer did not write (a folder without :data:`RUN_MARKER`, or with names outside
    :data:`RUN_FILES`) unless ``--resume``. A resume first removes the temporaries a kill left.
    A run that fails before its first checkpoint leaves the folder as it found it (a folder it
    created is removed again); one with a ``last.pt`` keeps it for ``--resume``.
    """
    if not main:  # rank 0 owns the folder
        yield
        return
    run_dir = Path(options.out)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir}: exists and is not a folder (name the run folder)")
    missing = [p for p in [run_dir, *run_dir.parents] if not p.exists()]
    created = missing[-1] if missing else None  # the outermost folder this run makes
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {run_dir}: cannot create the folder ({e.strerror or e})") from None
    held = False
    try:
        with exclusive_lock(run_dir / RUN_LOCK, f"--out {run_dir}"):
            held = True
            before = set(os.listdir(run_dir)) - {RUN_LOCK}
            foreign = sorted(n for n in before if n not in RUN_FILES and n != RUN_MARKER
                             and not (n.startswith(".") and n.endswith(TMP_SUFFIX)))
            if (before and RUN_MARKER not in before and not options.resume) or foreign:
                names = foreign or sorted(before)
                raise ValueError(f"--out {run_dir}: holds files scripts/train.py did not write "
                                 f"({', '.join(names[:5])}{' ...' if len(names) > 5 else ''}): choose a new or "
                                 "empty folder")
            _checked_run_dir(options)
            for tmp in _stray_temporaries(run_dir):
                tmp.unlink()
            atomic_write_json(run_dir / RUN_MARKER, {"written_by": "ssp_pose.train", "files": list(RUN_FILES)})
            try:
                yield
            except BaseException:
                if not (run_dir / "last.pt").is_file():  # nothing to resume: undo what this run wrote
                    for name in set(os.listdir(run_dir)) - before - {RUN_LOCK}:
                        target = run_dir / name
                        shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink()
                raise
    except BaseException:
        if held and created is not None and not (run_dir / "last.pt").is_file():
            shutil.rmtree(created, ignore_errors=True)  # a folder this run made (the other writer's is kept)
        raise


def _checked_run_dir(options: TrainOptions) -> tuple[Path, Path, Path]:
    run_dir = Path(options.out)
    last_path, final_path = run_dir / "last.pt", run_dir / "final.pt"
    if options.resume and not last_path.is_file():
        raise ValueError(f"--resume: {last_path} does not exist")
    if not options.resume and last_path.is_file():
        raise ValueError(f"--out {run_dir}: holds a checkpoint (last.pt) already; pass --resume to "
                         f"continue it or choose another folder")
    return run_dir, last_path, final_path


def _restore(cfg: Config, options: TrainOptions, last_path: Path, model, optimizer, dd: _Dist,
             device, ema=None) -> int:
    """Load ``last.pt`` into model, optimiser and weight average (and this process's RNG); the
    step reached."""
    ckpt = load_resume(last_path, device)
    saved = drop_removed_options(ckpt["config"], f"--resume {last_path}: config")
    if isinstance(saved, dict) and isinstance(saved.get("train"), dict):
        # a run written before train.precision existed trained in float32
        saved = {**saved, "train": {"precision": "fp32", **saved["train"]}}
    diff = config_diff(cfg.to_dict(), saved)
    if diff:
        raise ValueError(f"--resume: the config differs from the checkpoint's ({'; '.join(diff)})")
    diff = config_diff(options.data_options(), ckpt["data_options"])
    if diff:
        raise ValueError(f"--resume: the data options differ from the checkpoint's ({'; '.join(diff)})")
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    if ema is not None:
        ema.load_state_dict(ckpt["ema"])
    states = ckpt["rng"]
    if len(states) == dd.world_size:
        set_rng_state(states[dd.rank])
    elif dd.rank == 0:
        print(f"warning: checkpoint was written by {len(states)} processes, resuming with "
              f"{dd.world_size}: the data continue exactly, dropout draws do not", file=sys.stderr)
    return int(ckpt["step"])


def _build_model(cfg: Config, options: TrainOptions, dd: _Dist, device):
    """Model (the same initial weights on every process), optimiser, the wrapped net."""
    tc = cfg.train
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed % 2**32)
    random.seed(tc.seed)
    model = SSPPose(cfg).to(device)
    if dd.rank:  # own dropout streams per process; rank 0 keeps the single-process stream
        torch.manual_seed(int(np.random.SeedSequence([tc.seed, dd.rank]).generate_state(1)[0]))
    optimizer = build_optimizer(model, tc)
    if options.init is not None and not options.resume:
        try:
            model.load_state_dict(init_weights(options.init, cfg, model, device))
        except RuntimeError as e:  # keys or shapes that do not fit this model
            raise ValueError(f"--init {options.init}: its state dict does not fit the model "
                             f"({' '.join(str(e).split())[:300]})") from None
    return model, optimizer


@dataclass
class _Run:
    """The state one training run carries between steps (rank 0 owns the logs)."""

    cfg: Config
    options: TrainOptions
    dd: _Dist
    run_dir: Path
    last_path: Path
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    step: int
    stop: int
    validation: Any = None
    ema: Any = None
    log: CsvLog | None = None
    tb: Any = None
    columns: list[str] | None = None
    mean: RunningMean = field(default_factory=RunningMean)
    t_last: float = field(default_factory=time.perf_counter)
    last_terms: dict[str, float] = field(default_factory=dict)
    saved_at: int = -1

    @property
    def main(self) -> bool:
        return self.dd.rank == 0

    def save_checkpoint(self) -> None:
        states = [None] * self.dd.world_size
        if self.dd.enabled:
            dist.all_gather_object(states, rng_state())
        else:
            states = [rng_state()]
        if self.main:
            spe = self.cfg.train.steps_per_epoch
            atomic_torch_save({"version": CHECKPOINT_VERSION, "config": self.cfg.to_dict(),
                               "data_options": self.options.data_options(), "model": self.model.state_dict(),
                               "optimizer": self.optimizer.state_dict(), "step": self.step,
                               "epoch": self.step // spe, "batch_in_epoch": self.step % spe,
                               "total_steps": self.cfg.train.total_steps, "world_size": self.dd.world_size,
                               "rng": states, **({"ema": self.ema.state_dict()} if self.ema is not None else {})},
                              self.last_path)
        self.saved_at = self.step

    def record(self, terms: dict, grad_norm: torch.Tensor, lr: float) -> None:
        """Accumulate a step; write a ``log.csv`` row every ``log_every`` steps (and validate)."""
        if self.columns is None:
            self.columns = ["step", "epoch", "lr", "samples_per_s", "grad_norm"] + list(terms)
            if self.validation is not None:
                from ssp_pose.validate import METRICS
                self.columns += [f"val_{m}" for m in METRICS]
                if self.ema is not None:
                    self.columns += [f"ema_val_{m}" for m in METRICS]
            if self.main:
                resume_step = self.step - 1 if self.options.resume else None
                self.log = CsvLog(self.run_dir / "log.csv", self.columns, resume_step)
                self.tb = tensorboard_writer(self.run_dir / "tb")
        loss_keys = [c for c in self.columns[5:] if not c.startswith(("val_", "ema_val_"))]
        self.mean.add([grad_norm] + [terms[k] for k in loss_keys])
        if self.step % self.options.log_every and self.step != self.stop:
            return
        mean, n = self.mean.pop()
        if self.dd.enabled:
            dist.all_reduce(mean)
            mean = mean / self.dd.world_size
        now = time.perf_counter()
        self.last_terms = dict(zip(["grad_norm"] + loss_keys, mean.cpu().tolist()))
        row = {"step": self.step, "epoch": (self.step - 1) // self.cfg.train.steps_per_epoch, "lr": lr,
               "samples_per_s": n * self.cfg.train.batch_size / max(now - self.t_last, 1e-9),
               **self.last_terms}
        if self._validation_due():
            row.update(self.validation.evaluate(self.model, self.cfg, seed=self.cfg.train.seed))
            if self.ema is not None:
                row.update({f"ema_{k}": v for k, v in self.validation.evaluate(
                    self.ema.module, self.cfg, seed=self.cfg.train.seed).items()})
            now = time.perf_counter()  # validation time is not training time
        if self.main:
            self.log.write(row)
            if self.tb is not None:
                for k, v in row.items():
                    if k not in ("step", "epoch"):
                        self.tb.add_scalar(k if k in ("lr", "samples_per_s", "grad_norm") else f"loss/{k}", v,
                                           self.step)
            if self.validation is not None and "val_IoU75" in row:
                plot_curves(self.run_dir / "log.csv", self.run_dir / "curves.png", self.cfg.name)
        self.t_last = now

    def _validation_due(self) -> bool:
        if self.validation is None or not self.main:
            return False
        every = self.options.val_every or self.options.ckpt_every or self.cfg.train.steps_per_epoch
        return self.step % every == 0 or self.step == self.stop

    def close(self) -> None:
        for h in (self.log, self.tb):
            if h is not None:
                h.close()
        self.log = self.tb = None


def _write_run_files(run: _Run, datasets, device, num_workers: int) -> None:
    cfg, options, dd = run.cfg, run.options, run.dd
    print(f"SSP-Pose training, config {cfg.name!r}:\n{cfg.to_yaml()}", flush=True)
    print(f"data: {', '.join(f'{r} ({s}, {len(d)} instances)' for r, s, d in zip(options.data, options.sources, datasets))}"
          f"{'  ratio ' + ':'.join(map(str, options.ratio)) if len(datasets) > 1 else ''}; "
          f"{dd.world_size} process(es) on {device.type}; steps {run.step} -> {run.stop} of "
          f"{cfg.train.total_steps}", flush=True)
    atomic_write_text(run.run_dir / "config.yaml", cfg.to_yaml())
    atomic_write_text(run.run_dir / "run.json", json.dumps(
        {**options.data_options(), "world_size": dd.world_size, "device": device.type,
         "num_workers": num_workers, "instances": [len(d) for d in datasets]}, indent=1) + "\n")


def _train(cfg: Config, options: TrainOptions, dd: _Dist, use_cuda: bool) -> TrainResult:
    tc = cfg.train
    device = torch.device(f"cuda:{dd.local_rank}" if use_cuda else "cpu")
    if tc.batch_size % dd.world_size:
        raise ValueError(f"train.batch_size {tc.batch_size} is not divisible by the {dd.world_size} "
                         f"processes (it is the global batch)")
    if tc.batch_size // dd.world_size < 2:
        raise ValueError(f"train.batch_size {tc.batch_size} over {dd.world_size} processes leaves "
                         f"fewer than 2 samples per process (batch norm needs 2)")
    run_dir, last_path, final_path = _checked_run_dir(options)
    datasets = build_datasets(cfg, options)  # before anything is written: bad data -> no run folder
    validation = None
    if options.val_data is not None and dd.rank == 0:
        from ssp_pose.validate import ValidationSet
        validation = ValidationSet(options.val_data, options.val_split, options.val_frames)
        if len(validation) < options.val_frames:
            print(f"note: --val-frames {options.val_frames}, but the {options.val_split} split of "
                  f"{options.val_data} holds {len(validation)} frames: all {len(validation)} are scored", flush=True)
    model, optimizer = _build_model(cfg, options, dd, device)
    ema = build_ema(model, options.ema) if options.ema else None
    step = _restore(cfg, options, last_path, model, optimizer, dd, device, ema) if options.resume else 0
    if options.sync_bn and use_cuda and dd.enabled:
        # The heads' norms; the encoder's two-stream norms (observed / prior) stay per process.
        for name, child in list(model.named_children()):
            if name != "encoder":
                setattr(model, name, torch.nn.SyncBatchNorm.convert_sync_batchnorm(child))
    net = torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[dd.local_rank] if use_cuda else None) if dd.enabled else model

    spe, total = tc.steps_per_epoch, tc.total_steps
    sampler = MixedSampler([len(d) for d in datasets], options.ratio, num_samples=spe * tc.batch_size,
                           seed=tc.seed)
    stop = total if options.max_steps is None else min(int(options.max_steps), total)
    if options.max_steps is not None and options.max_steps > total and dd.rank == 0:
        print(f"note: --max-steps {options.max_steps} is beyond the schedule's {total} steps (train.epochs x "
              f"train.steps_per_epoch): the run stops at {total}; raise those to train longer", flush=True)
    ckpt_every = spe if options.ckpt_every is None else options.ckpt_every
    num_workers = tc.num_workers if options.num_workers is None else options.num_workers
    run = _Run(cfg, options, dd, run_dir, last_path, model, optimizer, step, stop, validation, ema,
               saved_at=step if options.resume else -1)
    if run.main:
        _write_run_files(run, datasets, device, num_workers)
    stop_signal = _StopSignal() if not dd.enabled else None
    bar = None
    net.train()
    try:
        if run.main and options.progress:
            from tqdm import tqdm
            bar = tqdm(total=stop, initial=run.step, desc=f"train {cfg.name}", dynamic_ncols=True)
        while run.step < stop:
            epoch, pos = divmod(run.step, spe)
            loader = epoch_loader(datasets, sampler, tc, epoch, pos, dd.rank, dd.world_size, num_workers,
                                  pin_memory=use_cuda)
            for batch in loader:
                lr = learning_rate(tc, run.step)
                terms, grad_norm = train_step(net, model, to_device(batch, device), cfg, optimizer, lr, run.step)
                if ema is not None:
                    ema.update_parameters(model)
                run.step += 1
                run.record(terms, grad_norm, lr)
                if bar is not None:
                    bar.set_postfix(loss=f"{run.last_terms.get('total', float('nan')):.4f}", lr=f"{lr:.2e}")
                    bar.update(1)
                if ckpt_every and run.step % ckpt_every == 0:
                    run.save_checkpoint()
                if stop_signal is not None and stop_signal.received:
                    if run.saved_at != run.step:
                        run.save_checkpoint()
                    print(f"\nstopped by signal {stop_signal.received} after step {run.step}; saved "
                          f"{last_path} (continue with --resume)", file=sys.stderr)
                    raise KeyboardInterrupt
                if run.step >= stop:
                    break
        if run.saved_at != run.step:
            run.save_checkpoint()
        if dd.enabled:
            _sync_and_check_replicas(model)
        if run.main:
            final = {"config": cfg.to_dict(), "step": run.step, "total_steps": total}
            atomic_torch_save({**final, "model": model.state_dict()}, final_path)
            if ema is not None:  # the same record, the averaged weights
                atomic_torch_save({**final, "model": ema.module.state_dict(), "ema": float(options.ema)},
                                  run_dir / "final_ema.pt")
            # every run's folder gets its curves (the validation ones too when --val-data scored any)
            plot_curves(run_dir / "log.csv", run_dir / "curves.png", cfg.name)
            if bar is not None:
                bar.close()
                bar = None
            print(f"done: step {run.step} of {total}; wrote {final_path}", flush=True)
    finally:
        if stop_signal is not None:
            stop_signal.restore()
        if bar is not None:
            bar.close()
        run.close()
    return TrainResult(run.step, run_dir, run.last_terms, model)

class _StopSignal:
    """SIGINT / SIGTERM during a single-process run: finish the current step, write last.pt,
    then stop (a second SIGINT stops at once). Not installed under torchrun, whose processes
    would get the signal at different steps; there the periodic checkpoints apply."""

    def __init__(self):
        self.received = None
        self._previous = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def restore(self):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def _sync_and_check_replicas(model: torch.nn.Module) -> None:
    """Make the replicas' buffers rank 0's and verify that the whole state is identical.

    DDP broadcasts rank 0's buffers (batch-norm running statistics) at the start of each forward,
    so after the last forward each process has updated them with its own shard: take rank 0's,
    as a fresh forward would. Parameters are kept identical by the averaged gradients; a
    checksum per process verifies that (and the buffers) once at the end.
    """
    with torch.no_grad():
        for buf in model.buffers():
            dist.broadcast(buf, src=0)
        flat = torch.cat([p.detach().double().flatten() for p in model.state_dict().values()
                          if p.dtype.is_floating_point])
        sig = torch.stack([flat.sum(), (flat * torch.arange(flat.numel(), device=flat.device,
                                                            dtype=flat.dtype).remainder(9973)).sum()])
    sigs = [None] * dist.get_world_size()
    dist.all_gather_object(sigs, sig.cpu().tolist())
    if any(s != sigs[0] for s in sigs):
        raise RuntimeError(f"DDP replicas diverged: parameter checksums {sigs}")
