"""Rewrites of a trained checkpoint without retraining it: the shared plumbing of
``scripts/calibrate_bn.py`` (batch-norm statistics) and ``scripts/refit_axis_head.py`` (the r_y
branch's last layers).

Each loads a checkpoint (:func:`load_for_rewrite`), draws samples from the first frames of a
train split (:func:`first_frames_pool`), changes some tensors of the model and writes the input
checkpoint with the new state in the file's own dtypes (fp16 for a shipped file) plus the
script's record (:func:`save_rewritten`), atomically; the input file is left as it was
(:func:`check_rewrite_paths`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from simdata.utils.outputs import check_output_file
from ssp_pose.checkpoint import atomic_torch_save
from ssp_pose.config import Config
from ssp_pose.model import SSPPose


def check_rewrite_paths(checkpoint, data, out) -> None:
    """ValueError unless ``data`` is a directory and ``out`` is a file path (not a folder, its
    folder there) other than the ``checkpoint`` file: checked before the work, not after it."""
    if Path(out).resolve() == Path(checkpoint).resolve():
        raise ValueError("--out must differ from --checkpoint (the input is kept as it was)")
    check_output_file(out, "--out")
    if not Path(data).is_dir():
        raise ValueError(f"--data {data}: not a directory")


def check_positive(**values) -> None:
    """ValueError naming the first ``--name`` whose value is given (not None) and below 1."""
    for name, v in values.items():
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {v}")


def load_for_rewrite(checkpoint: str | os.PathLike) -> tuple[dict, Config, SSPPose, dict]:
    """The checkpoint dict, its config, its model in float32 and its stored dtypes by key;
    errors name ``--checkpoint``."""
    from ssp_pose.infer import load_model

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"--checkpoint {checkpoint}: no such file")
    try:
        ckpt, config, model = load_model(checkpoint)
    except ValueError as e:
        raise ValueError(f"--checkpoint {e}") from None
    return ckpt, config, model, {k: v.dtype for k, v in ckpt["model"].items()}


def first_frames_pool(ds, frames: int | None, data) -> np.ndarray:
    """Indices of ``ds``'s samples in its first ``frames`` frames (list order, i.e. generation
    order: a split that grows does not change the pool); all with None. At least 2."""
    if frames is not None and frames > len(ds.frames):
        raise ValueError(f"--frames {frames}: the train split of {data} has {len(ds.frames)} frames")
    pool = np.flatnonzero(ds.instances["frame"] < (len(ds.frames) if frames is None else frames))
    if len(pool) < 2:
        raise ValueError(f"--data {data}: the train split has {len(pool)} samples there, need at least 2")
    return pool


def save_rewritten(ckpt: dict, model: torch.nn.Module, dtypes: dict, out, **fields) -> None:
    """Write ``ckpt`` with ``model``'s state in the stored ``dtypes`` and ``fields`` (records, a
    new config) set, atomically. A tensor the file lacked (the priors' batch-norm statistics,
    before they were kept apart) takes its shared counterpart's dtype, else its own."""
    state = {k: v.to(dtypes.get(k, dtypes.get(k.replace("prior_", ""), v.dtype)))
             for k, v in model.state_dict().items()}
    atomic_torch_save({**ckpt, "model": state, **fields}, out)
