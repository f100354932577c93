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
at a fixed ratio by :class:`simdata.dataset.MixedSampler` (GPV-Pose: CAMERA : Real = 3 : 1).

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

Run folder ``RUN_DIR``: ``config.yaml`` (the :class:`~ssp_pose.config.Config`), ``run.json`` (the
data options), ``log.csv`` (every loss term, the learning rate and the gradient norm),
``last.pt`` (resume checkpoint, written atomically), ``final.pt`` (``{"config", "model", "step",
"total_steps"}``, read by the inference loader), ``tb/`` (TensorBoard, when installed).
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.utils.data import ConcatDataset, DataLoader, Sampler

from simdata.dataset import SOURCES, AugmentConfig, MixedSampler, PoseDataset, collate
from simdata.nocs_io import atomic_write_bytes
from simdata.prior import load_prior, subsample_prior
from ssp_pose.config import Config, TrainConfig
from ssp_pose.losses import ssp_pose_loss
from ssp_pose.model import SSPPose

CHECKPOINT_VERSION = 1
#: Sample ratio CAMERA : Real of GPV-Pose's ``CAMERA+Real`` training.
DEFAULT_RATIO = (3, 1)
#: Run options that change what is trained on; a resume must not change them.
_DATA_OPTIONS = ("data", "ratio", "real_source", "augment", "mask_mode", "depth", "prior")


# --------------------------------------------------------------------------------------------
# Options and config
@dataclass
class TrainOptions:
    """How to run a training (everything that is not a hyper-parameter of :class:`Config`).

    Args:
        data: dataset roots. The first is read as source ``"CAMERA"`` (our generator's output or
            an SPD-prepared CAMERA25 root), a second one as ``real_source`` (public REAL275).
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
        augment: FS-Net-style augmentation (:class:`simdata.dataset.AugmentConfig` defaults).
        mask_mode: ``"gt"`` or ``"perturbed"`` (detector-like masks) observed masks.
        depth: ``"noisy"`` (sensor depth) or ``"clean"`` (our generator's noise-free depth).
        prior: ``.npy`` (6, 1024, 3) category priors; None = ``simdata.prior.load_prior()``.
        progress: tqdm progress bar (rank 0).
        sync_bn: SyncBatchNorm across processes (CUDA only).
    """

    data: Sequence[str | os.PathLike]
    out: str | os.PathLike
    ratio: Sequence[int] | None = None
    max_steps: int | None = None
    resume: bool = False
    init: str | os.PathLike | None = None
    num_workers: int | None = None
    device: str = "auto"
    log_every: int = 10
    ckpt_every: int | None = None
    real_source: str = "Real"
    augment: bool = True
    mask_mode: str = "gt"
    depth: str = "noisy"
    prior: str | os.PathLike | None = None
    progress: bool = True
    sync_bn: bool = False

    def __post_init__(self):
        if isinstance(self.data, (str, os.PathLike)):
            self.data = [self.data]
        self.data = [str(d) for d in self.data]
        if not 1 <= len(self.data) <= 2:
            raise ValueError(f"--data: expected one or two dataset roots, got {len(self.data)}")
        for root in self.data:
            if not Path(root).is_dir():
                raise ValueError(f"--data {root}: not a directory")
        if self.init is not None and not Path(self.init).is_file():
            raise ValueError(f"--init {self.init}: no such checkpoint file")
        if self.ratio is None:
            self.ratio = DEFAULT_RATIO if len(self.data) == 2 else (1,)
        self.ratio = tuple(self.ratio)
        if len(self.ratio) != len(self.data) or any(
                isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 1 for r in self.ratio):
            raise ValueError(f"--ratio: expected {len(self.data)} positive integer(s), one per --data, "
                             f"got {self.ratio}")
        self.ratio = tuple(int(r) for r in self.ratio)
        for name in ("max_steps", "num_workers", "ckpt_every"):
            v = getattr(self, name)
            low = 1 if name == "max_steps" else 0
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low):
                raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= {low}, got {v!r}")
        if isinstance(self.log_every, bool) or not isinstance(self.log_every, int) or self.log_every < 1:
            raise ValueError(f"--log-every: expected a positive integer, got {self.log_every!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"--device: expected 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available")
        if self.real_source not in SOURCES:
            raise ValueError(f"--real-source: expected one of {SOURCES}, got {self.real_source!r}")
        if self.mask_mode not in ("gt", "perturbed"):
            raise ValueError(f"--mask-mode: expected 'gt' or 'perturbed', got {self.mask_mode!r}")
        if self.depth not in ("noisy", "clean"):
            raise ValueError(f"--depth: expected 'noisy' or 'clean', got {self.depth!r}")
        if self.prior is not None:
            self.prior = str(self.prior)
            if not Path(self.prior).is_file():
                raise ValueError(f"--prior {self.prior}: file not found")
        self.out = str(self.out)

    @property
    def sources(self) -> list[str]:
        return ["CAMERA"] + [self.real_source] * (len(self.data) - 1)

    def data_options(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in _DATA_OPTIONS}
        d["data"] = [str(Path(p).resolve()) for p in self.data]
        d["ratio"] = list(self.ratio)
        d["prior"] = None if self.prior is None else str(Path(self.prior).resolve())
        if self.init is not None:  # absent without --init: older runs resume as before
            d["init"] = str(Path(self.init).resolve())
        return d


def _set_by_path(data: dict, dotted: str, value) -> None:
    keys = dotted.split(".")
    if not all(keys):
        raise ValueError(f"--set {dotted}: expected KEY or SECTION.KEY")
    node = data
    for k in keys[:-1]:
        child = node.get(k)
        if child is None:
            child = node[k] = {}
        if not isinstance(child, dict):
            raise ValueError(f"--set {dotted}: {k!r} is not a section")
        node = child
    node[keys[-1]] = value


def load_config(path: str | os.PathLike, overrides: Sequence[str] = ()) -> Config:
    """Read a config YAML and apply ``SECTION.KEY=VALUE`` overrides (values parsed as YAML, so
    ``train.lr=1e-3``, ``model.direct=false``, ``model.gcn_widths=[8,8,16,16,32]``).
    Unknown keys, in the file or an override, are a ValueError naming the file and key."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config {path}: file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise ValueError(f"--config {path}: not valid YAML ({e})") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a mapping at the top level")
    for item in overrides:
        key, sep, text = str(item).partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"--set {item!r}: value is not valid YAML ({e})") from None
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        _set_by_path(data, key.strip(), value)
    try:
        return Config.from_dict(data)
    except (ValueError, TypeError) as e:
        where = f"{path}" + (f" with --set {list(overrides)}" if overrides else "")
        raise ValueError(f"{where}: {e}") from None


def parse_ratio(text: str) -> tuple[int, ...]:
    """``"3:1"`` -> (3, 1); ValueError naming ``--ratio`` otherwise."""
    parts = str(text).split(":")
    try:
        ratio = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--ratio {text!r}: expected positive integers separated by ':' (e.g. 3:1)") from None
    if len(ratio) < 2 or any(r < 1 for r in ratio):
        raise ValueError(f"--ratio {text!r}: expected two or more positive integers separated by ':' (e.g. 3:1)")
    return ratio


# --------------------------------------------------------------------------------------------
# Optimiser and schedule
def build_optimizer(model: torch.nn.Module, train_cfg: TrainConfig) -> torch.optim.Optimizer:
    """Ranger (``pytorch_optimizer.Ranger``: RAdam + Lookahead k=6, alpha=0.5, gradient
    centralisation, betas (0.95, 0.999), eps 1e-5 - Less Wright's Ranger defaults, which FS-Net /
    GPV-Pose use), or Adam / AdamW.

    ``degenerated_to_sgd=True`` as the original Ranger: during the first steps, before RAdam's
    variance rectification applies, it takes a bias-corrected momentum step. (With False,
    pytorch_optimizer 4.1's Ranger adds +lr * exp_avg there, i.e. steps *up* the gradient, while
    its RAdam skips those steps.)
    """
    params = [p for p in model.parameters() if p.requires_grad]
    if train_cfg.optimizer == "ranger":
        from pytorch_optimizer import Ranger

        return Ranger(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay,
                      degenerated_to_sgd=True)
    if train_cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    return torch.optim.AdamW(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)


def check_train_config(tc: TrainConfig) -> None:
    """The numeric fields TrainConfig does not check itself (a YAML ``1e-3`` without a dot is a
    string, which would fail only deep inside the optimiser); ValueError naming the key."""
    def number(name, low=None, high=None):
        v = getattr(tc, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            hint = " (YAML reads 1e-3 without a dot as a string: write 1.0e-3)" if isinstance(v, str) else ""
            raise ValueError(f"train.{name}: expected a number, got {v!r}{hint}")
        if (low is not None and v < low) or (high is not None and v > high):
            raise ValueError(f"train.{name}: expected a value in [{low}, {high}], got {v!r}")
    number("lr", 0.0)
    number("weight_decay", 0.0)
    number("anneal_start", 0.0, 1.0)
    number("lr_final_factor", 0.0, 1.0)
    number("grad_clip")
    for name in ("num_workers", "seed"):
        v = getattr(tc, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"train.{name}: expected a non-negative integer, got {v!r}")


def learning_rate(train_cfg: TrainConfig, step: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based): ``lr * lr_factor(step)``."""
    return train_cfg.lr * train_cfg.lr_factor(step)


# --------------------------------------------------------------------------------------------
# Data
def build_datasets(cfg: Config, options: TrainOptions) -> list[PoseDataset]:
    """One :class:`PoseDataset` (train split) per ``options.data`` root."""
    try:
        prior = load_prior(options.prior)
    except FileNotFoundError as e:
        raise ValueError(str(e)) from None
    prior = subsample_prior(prior, cfg.model.n_prior_points)
    augment = AugmentConfig() if options.augment else None
    datasets = []
    for k, (root, source) in enumerate(zip(options.data, options.sources)):
        list_file = Path(root) / source / "train_list.txt"
        if not list_file.is_file():
            raise ValueError(f"--data {root}: no {source}/train_list.txt (expected an SPD-prepared "
                             f"root with a {source} train split)")
        ds = PoseDataset(root, source=source, split="train", n_points=cfg.model.n_points,
                         augment=augment, mask_mode=options.mask_mode, prior=prior,
                         seed=cfg.train.seed + 7919 * k, depth=options.depth)
        if len(ds) == 0:
            raise ValueError(f"--data {root}: the {source} train split has no object instances")
        datasets.append(ds)
    return datasets


class EpochBatchSampler(Sampler[list[int]]):
    """The index batches of one training epoch for one process, from step ``start`` on.

    The epoch's global order is ``MixedSampler`` with ``steps_per_epoch * batch_size`` indices
    (its ``set_epoch`` already applied); global batch ``s`` is ``order[s B:(s + 1) B]`` and process
    ``rank`` of ``world_size`` takes its entries ``rank, rank + W, ...`` (DistributedSampler's
    interleaving), ``B / W`` of them.
    """

    def __init__(self, sampler: MixedSampler, batch_size: int, steps: int, start: int = 0,
                 rank: int = 0, world_size: int = 1):
        if batch_size % world_size:
            raise ValueError(f"train.batch_size {batch_size} is not divisible by the {world_size} processes")
        if len(sampler) < steps * batch_size:
            raise ValueError(f"sampler: {len(sampler)} indices < {steps} steps x {batch_size}")
        self.sampler, self.batch_size, self.steps = sampler, int(batch_size), int(steps)
        self.start, self.rank, self.world_size = int(start), int(rank), int(world_size)

    def __len__(self) -> int:
        return self.steps - self.start

    def __iter__(self) -> Iterator[list[int]]:
        order = list(iter(self.sampler))
        b = self.batch_size
        for s in range(self.start, self.steps):
            yield order[s * b:(s + 1) * b][self.rank::self.world_size]


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


# --------------------------------------------------------------------------------------------
# Checkpoints, RNG, logs
def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` written atomically and fsync'ed (temporary file beside it, then rename)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue(), fsync=True)


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def rng_state() -> dict[str, Any]:
    """This process's torch (CPU and CUDA), numpy-global and Python RNG states."""
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {vb!r} -> {va!r}")
    return out


class CsvLog:
    """``log.csv`` with a fixed header: step, epoch, lr, samples_per_s, then the loss terms.
    Opening for a resume drops rows past the checkpoint's step (they will be redone)."""

    def __init__(self, path: Path, columns: list[str], resume_step: int | None):
        self.path, self.columns = path, columns
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            if rows and rows[0] != columns:
                raise ValueError(f"{path}: its columns {rows[0]} differ from this run's {columns}")
            keep = [r for r in rows[1:] if r and int(r[0]) <= resume_step]
            buf = io.StringIO()
            csv.writer(buf).writerows([columns] + keep)
            _atomic_write_text(path, buf.getvalue())
        else:
            buf = io.StringIO()
            csv.writer(buf).writerow(columns)
            _atomic_write_text(path, buf.getvalue())
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)

    def write(self, row: dict[str, float]) -> None:
        self.writer.writerow([repr(float(row[c])) if c not in ("step", "epoch") else int(row[c])
                              for c in self.columns])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))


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


def _init_weights(path, cfg: Config, model: torch.nn.Module, device) -> dict:
    """The model weights of checkpoint ``path`` (fp16 shipped ones cast back), checked against ``cfg``."""
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise ValueError(f"--init {path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"--init {path}: not an ssp_pose checkpoint (no 'model' and 'config')")
    diff = _config_diff(cfg.to_dict()["model"], ckpt["config"].get("model", {}))
    if diff:
        raise ValueError(f"--init {path}: its model config differs ({'; '.join(diff)})")
    reference = model.state_dict()
    return {k: v.to(reference[k].dtype) if k in reference else v for k, v in ckpt["model"].items()}


def train(cfg: Config, options: TrainOptions) -> TrainResult:
    """Train ``cfg`` on ``options.data`` into ``options.out`` (see the module docstring).

    Raises ValueError for bad input (missing data, a checkpoint in ``out`` without ``resume``,
    a resume with a different config or data, a batch not divisible by the processes).
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"cfg: expected a Config, got {type(cfg).__name__}")
    if not isinstance(options, TrainOptions):
        raise ValueError(f"options: expected TrainOptions, got {type(options).__name__}")
    check_train_config(cfg.train)
    use_cuda = options.device == "cuda" or (options.device == "auto" and torch.cuda.is_available())
    dd = _init_distributed(use_cuda)
    try:
        return _train(cfg, options, dd, use_cuda)
    finally:
        if dd.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: Config, options: TrainOptions, dd: _Dist, use_cuda: bool) -> TrainResult:
    tc = cfg.train
    main = dd.rank == 0
    device = torch.device(f"cuda:{dd.local_rank}" if use_cuda else "cpu")
    if tc.batch_size % dd.world_size:
        raise ValueError(f"train.batch_size {tc.batch_size} is not divisible by the {dd.world_size} "
                         f"processes (it is the global batch)")
    if tc.batch_size // dd.world_size < 2:
        raise ValueError(f"train.batch_size {tc.batch_size} over {dd.world_size} processes leaves "
                         f"fewer than 2 samples per process (batch norm needs 2)")
    run_dir = Path(options.out)
    last_path, final_path = run_dir / "last.pt", run_dir / "final.pt"
    if options.resume and not last_path.is_file():
        raise ValueError(f"--resume: {last_path} does not exist")
    if not options.resume and last_path.is_file():
        raise ValueError(f"--out {run_dir}: holds a checkpoint (last.pt) already; pass --resume to "
                         f"continue it or choose another folder")

    datasets = build_datasets(cfg, options)  # before anything is written: bad data -> no run folder
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)

    # Model: the same initial weights on every process (same seed; DDP also broadcasts rank 0's).
    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed % 2**32)
    random.seed(tc.seed)
    model = SSPPose(cfg).to(device)
    if dd.rank:  # own dropout streams per process; rank 0 keeps the single-process stream
        torch.manual_seed(int(np.random.SeedSequence([tc.seed, dd.rank]).generate_state(1)[0]))
    optimizer = build_optimizer(model, tc)
    step = 0
    if options.init is not None and not options.resume:
        model.load_state_dict(_init_weights(options.init, cfg, model, device))
    if options.resume:
        ckpt = torch.load(last_path, map_location=device, weights_only=False)
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{last_path}: checkpoint version {ckpt.get('version')!r}, expected "
                             f"{CHECKPOINT_VERSION}")
        diff = _config_diff(cfg.to_dict(), ckpt["config"])
        if diff:
            raise ValueError(f"--resume: the config differs from the checkpoint's ({'; '.join(diff)})")
        diff = _config_diff(options.data_options(), ckpt["data_options"])
        if diff:
            raise ValueError(f"--resume: the data options differ from the checkpoint's ({'; '.join(diff)})")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        del ckpt["model"], ckpt["optimizer"]
        states = ckpt["rng"]
        if len(states) == dd.world_size:
            set_rng_state(states[dd.rank])
        elif main:
            print(f"warning: checkpoint was written by {len(states)} processes, resuming with "
                  f"{dd.world_size}: the data continue exactly, dropout draws do not", file=sys.stderr)
    if options.sync_bn and use_cuda and dd.enabled:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    net = model
    if dd.enabled:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dd.local_rank] if use_cuda else None)

    concat = ConcatDataset(datasets)
    spe, total = tc.steps_per_epoch, tc.total_steps
    sampler = MixedSampler([len(d) for d in datasets], options.ratio, num_samples=spe * tc.batch_size,
                           seed=tc.seed)
    stop = total if options.max_steps is None else min(int(options.max_steps), total)
    ckpt_every = spe if options.ckpt_every is None else options.ckpt_every
    num_workers = tc.num_workers if options.num_workers is None else options.num_workers

    if main:
        print(f"SSP-Pose training, config {cfg.name!r}:\n{cfg.to_yaml()}", flush=True)
        print(f"data: {', '.join(f'{r} ({s}, {len(d)} instances)' for r, s, d in zip(options.data, options.sources, datasets))}"
              f"{'  ratio ' + ':'.join(map(str, options.ratio)) if len(datasets) > 1 else ''}; "
              f"{dd.world_size} process(es) on {device.type}; steps {step} -> {stop} of {total}", flush=True)
        _atomic_write_text(run_dir / "config.yaml", cfg.to_yaml())
        _atomic_write_text(run_dir / "run.json", json.dumps(
            {**options.data_options(), "world_size": dd.world_size, "device": device.type,
             "num_workers": num_workers, "instances": [len(d) for d in datasets]}, indent=1) + "\n")

    def save_checkpoint():
        states = [None] * dd.world_size
        if dd.enabled:
            dist.all_gather_object(states, rng_state())
        else:
            states = [rng_state()]
        if main:
            atomic_torch_save({"version": CHECKPOINT_VERSION, "config": cfg.to_dict(),
                               "data_options": options.data_options(), "model": model.state_dict(),
                               "optimizer": optimizer.state_dict(), "step": step,
                               "epoch": step // spe, "batch_in_epoch": step % spe, "total_steps": total,
                               "world_size": dd.world_size, "rng": states}, last_path)

    log = tb = bar = None
    columns: list[str] | None = None
    sums: torch.Tensor | None = None
    n_sum, t_last = 0, time.perf_counter()
    last_terms: dict[str, float] = {}
    start_step = step
    saved_at = step if options.resume else -1
    stop_signal = _StopSignal() if not dd.enabled else None
    net.train()
    try:
        if main and options.progress:
            from tqdm import tqdm
            bar = tqdm(total=stop, initial=step, desc=f"train {cfg.name}", dynamic_ncols=True)
        while step < stop:
            epoch, pos = divmod(step, spe)
            sampler.set_epoch(epoch)
            for d in datasets:
                d.set_epoch(epoch)
            batches = EpochBatchSampler(sampler, tc.batch_size, spe, pos, dd.rank, dd.world_size)
            # A private generator: creating a DataLoader iterator draws a seed, which must not
            # come from the global torch RNG (it would make a resume diverge from a straight run).
            loader = DataLoader(concat, batch_sampler=batches, collate_fn=collate, num_workers=num_workers,
                                pin_memory=use_cuda, generator=torch.Generator().manual_seed(tc.seed + epoch))
            for batch in loader:
                lr = learning_rate(tc, step)
                for g in optimizer.param_groups:
                    g["lr"] = lr
                batch = _to_device(batch, device)
                outputs = net(batch)
                terms = ssp_pose_loss(outputs, batch, cfg)
                loss = terms["total"]
                if not torch.isfinite(loss):
                    bad = {k: float(v) for k, v in terms.items()}
                    raise FloatingPointError(f"step {step}: non-finite loss {bad}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if tc.grad_clip > 0:
                    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                else:
                    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), math.inf)
                optimizer.step()
                step += 1

                if columns is None:
                    columns = ["step", "epoch", "lr", "samples_per_s", "grad_norm"] + list(terms)
                    if main:
                        log = CsvLog(run_dir / "log.csv", columns, start_step if options.resume else None)
                        tb = _tensorboard(run_dir / "tb")
                # Summed on the device; read back only when a row is written (no sync a step).
                vals = torch.stack([grad_norm.detach()] + [terms[k].detach() for k in columns[5:]]).double()
                sums = vals if sums is None else sums + vals
                n_sum += 1
                if step % options.log_every == 0 or step == stop:
                    mean = sums / n_sum
                    if dd.enabled:
                        dist.all_reduce(mean)
                        mean = mean / dd.world_size
                    mean = mean.cpu()
                    now = time.perf_counter()
                    last_terms = dict(zip(columns[4:], mean.tolist()))
                    row = {"step": step, "epoch": (step - 1) // spe, "lr": lr,
                           "samples_per_s": n_sum * tc.batch_size / max(now - t_last, 1e-9), **last_terms}
                    if main:
                        log.write(row)
                        if tb is not None:
                            for k, v in row.items():
                                if k not in ("step", "epoch"):
                                    tb.add_scalar(k if k in ("lr", "samples_per_s", "grad_norm") else f"loss/{k}",
                                                  v, step)
                        if bar is not None:
                            bar.set_postfix(loss=f"{last_terms['total']:.4f}", lr=f"{lr:.2e}")
                    sums, n_sum, t_last = None, 0, now
                if bar is not None:
                    bar.update(1)
                if ckpt_every and step % ckpt_every == 0:
                    save_checkpoint()
                    saved_at = step
                if stop_signal is not None and stop_signal.received:
                    if saved_at != step:
                        save_checkpoint()
                    print(f"\nstopped by signal {stop_signal.received} after step {step}; saved {last_path} "
                          f"(continue with --resume)", file=sys.stderr)
                    raise KeyboardInterrupt
                if step >= stop:
                    break
        if saved_at != step:
            save_checkpoint()
        if dd.enabled:
            _sync_and_check_replicas(model)
        if main:
            atomic_torch_save({"config": cfg.to_dict(), "model": model.state_dict(), "step": step,
                               "total_steps": total}, final_path)
            if bar is not None:
                bar.close()
                bar = None
            print(f"done: step {step} of {total}; wrote {final_path}", flush=True)
    finally:
        if stop_signal is not None:
            stop_signal.restore()
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if tb is not None:
            tb.close()
    return TrainResult(step, run_dir, last_terms, model)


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
