"""The training loop body: the optimiser and its schedule, the batches of an epoch, one step.

torchvision's detection references split a trainer into ``train.py`` (orchestration),
``engine.py`` (the loop body) and ``utils.py`` (logging); this is the middle part. Everything here
is a plain function of its arguments, so a notebook can drive a model with it directly::

    optimizer = build_optimizer(model, cfg.train)
    for step, batch in enumerate(loader):
        terms, grad_norm = train_step(model, model, batch, cfg, optimizer, learning_rate(cfg.train, step))
"""
from __future__ import annotations

import math
import signal
from collections.abc import Iterator

import torch
from torch.utils.data import ConcatDataset, DataLoader, Sampler

from ssp_pose.data.dataset import MixedSampler, collate
from ssp_pose.config import Config, TrainConfig
from ssp_pose.losses import ssp_pose_loss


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


def build_ema(model: torch.nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """An exponential moving average of ``model``'s weights *and* buffers (batch-norm statistics):
    ``torch.optim.swa_utils.AveragedModel`` with ``get_ema_multi_avg_fn(decay)``. Its first update
    copies the model; each later one moves every floating-point tensor ``1 - decay`` of the way to
    the model's (a horizon of about ``1 / (1 - decay)`` steps). Not in the paper, nor in GPV-Pose or
    RBP-Pose: an option of ours (``--ema``)."""
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    if not 0 < decay < 1:
        raise ValueError(f"--ema: expected a decay in (0, 1), got {decay!r}")
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def learning_rate(train_cfg: TrainConfig, step: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based): ``lr * lr_factor(step)``."""
    return train_cfg.lr * train_cfg.lr_factor(step)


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


def epoch_loader(datasets, sampler: MixedSampler, train_cfg: TrainConfig, epoch: int, start: int,
                 rank: int = 0, world_size: int = 1, num_workers: int = 0,
                 pin_memory: bool = False) -> DataLoader:
    """The DataLoader of epoch ``epoch`` from its batch ``start`` on (the data of a step is a pure
    function of ``(seed, step)``: the epoch fixes the order and the augmentation draws)."""
    sampler.set_epoch(epoch)
    for d in datasets:
        d.set_epoch(epoch)
    batches = EpochBatchSampler(sampler, train_cfg.batch_size, train_cfg.steps_per_epoch, start,
                                rank, world_size)
    # A private generator: creating a DataLoader iterator draws a seed, which must not come from
    # the global torch RNG (it would make a resume diverge from a straight run).
    return DataLoader(ConcatDataset(list(datasets)), batch_sampler=batches, collate_fn=collate,
                      num_workers=num_workers, pin_memory=pin_memory,
                      persistent_workers=False, prefetch_factor=4 if num_workers else None,
                      generator=torch.Generator().manual_seed(train_cfg.seed + epoch),
                      worker_init_fn=_worker_ignores_sigterm if num_workers else None)


def _worker_ignores_sigterm(worker_id: int) -> None:
    """A SIGTERM sent to the whole process group (``kill -- -PGID``, a job scheduler) reaches the
    loader's workers too: a worker it killed made the training process fail ("DataLoader worker
    is killed by signal") instead of finishing its step and writing ``last.pt``. The workers
    ignore it; the training process stops them when it stops (a worker also exits when it sees
    its parent gone)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
            for k, v in batch.items()}


def autocast_forward(net: torch.nn.Module, batch: dict, precision: str = "fp32") -> dict:
    """``net(batch)``; with ``precision`` ``"bf16"`` under ``torch.autocast`` in bfloat16 on the
    batch's device, the floating-point outputs returned in float32 (the loss is taken in it)."""
    if precision == "fp32":
        return net(batch)
    if precision != "bf16":
        raise ValueError(f"train.precision: expected 'fp32' or 'bf16', got {precision!r}")
    with torch.autocast(batch["points"].device.type, dtype=torch.bfloat16):
        outputs = net(batch)
    return {k: v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v
            for k, v in outputs.items()}


def train_step(net: torch.nn.Module, model: torch.nn.Module, batch: dict, cfg: Config,
               optimizer: torch.optim.Optimizer, lr: float, step: int = 0):
    """One optimiser step: forward (``net``, possibly DDP-wrapped ``model``, at ``train.precision``:
    :func:`autocast_forward`), every loss term, backward, gradient-norm clipping at
    ``train.grad_clip`` (GPV-Pose's 5; 0 = none), update.

    Returns ``(terms, grad_norm)`` (scalar tensors, not synchronised). A non-finite loss raises
    FloatingPointError naming the step and the terms.
    """
    for g in optimizer.param_groups:
        g["lr"] = lr
    outputs = autocast_forward(net, batch, cfg.train.precision)
    terms = ssp_pose_loss(outputs, batch, cfg)
    loss = terms["total"]
    if not torch.isfinite(loss):
        raise FloatingPointError(f"step {step}: non-finite loss {({k: float(v) for k, v in terms.items()})}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    clip = cfg.train.grad_clip if cfg.train.grad_clip else math.inf
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    optimizer.step()
    return terms, grad_norm
