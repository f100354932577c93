"""Training checkpoints: atomic saves, RNG state, config comparison, warm-start weights.

A resume checkpoint (``RUN_DIR/last.pt``) is ``{"version", "config", "data_options", "model",
"optimizer", "step", "epoch", "batch_in_epoch", "total_steps", "world_size", "rng"}``; a final one
(``final.pt``, read by :class:`ssp_pose.infer.Predictor`) is ``{"config", "model", "step",
"total_steps"}``. Both are written atomically (:func:`atomic_torch_save`). Checkpoints written
hold only tensors, numbers, strings and plain containers (the RNG states too: :func:`rng_state`),
and every loader reads them with ``torch.load(weights_only=True)`` - the resume of a run folder
(``--resume``) as much as weights from elsewhere (``--init``) - so no checkpoint can run code.
"""
from __future__ import annotations

import os
import pickle
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simdata.utils.atomic import atomic_save
from simdata.utils.cli import first_line
from ssp_pose.config import Config, drop_removed_options

CHECKPOINT_VERSION = 1
#: Model-config keys that shape no parameter: a warm start may change them.
_FREE_MODEL_KEYS = ("n_points", "dropout", "ransac_iterations", "ransac_inlier_threshold", "ransac_seed")


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` written atomically and fsync'ed (temporary file beside it, then rename)."""
    return atomic_save(path, lambda f: torch.save(obj, f), fsync=True)


def half_weights(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict with its floating-point tensors in fp16 (how shipped and device-trained
    checkpoints are stored; :func:`init_weights` and the inference loader read them back)."""
    return {k: v.half() if v.is_floating_point() else v for k, v in state.items()}


def rng_state() -> dict[str, Any]:
    """This process's torch (CPU and CUDA), numpy-global and Python RNG states, in plain types and
    tensors only (numpy's key array as a list), so a ``last.pt`` holding them loads with
    ``torch.load(weights_only=True)`` as every other checkpoint of the project does."""
    name, key, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy": (str(name), [int(k) for k in key], int(pos), int(has_gauss), float(cached)),
            "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    name, key, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(key, dtype=np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])


def weights_only_reason(e: BaseException) -> str:
    """torch.load's reason on one line: for weights-only refusals, the unpickler's own words
    (which global or opcode it refused), not the paragraphs of advice around them."""
    paras = [p for p in re.split(r"\n\s*\n", str(e)) if p.strip()]
    reason = [p for p in paras if not p.lstrip().startswith(("Weights only load failed", "Check the documentation"))]
    text = " ".join(reason or paras)
    text = " ".join(text.split("WeightsUnpickler error:", 1)[-1].split())
    return text if len(text) <= 300 else text[:297] + "..."


def config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """``"key: old -> new"`` for every (nested) key whose value differs between ``b`` and ``a``."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {vb!r} -> {va!r}")
    return out


def load_resume(path: Path, device) -> dict:
    """This trainer's own ``last.pt``, read with ``torch.load(weights_only=True)``: a run folder may
    come from someone else, and a file that names any other global (code it would run) is refused
    before anything is called. An unreadable or refused file raises ValueError naming it."""
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:  # a global the weights-only unpickler refuses
        raise ValueError(f"--resume {path}: not loadable with torch.load(weights_only=True): it holds objects other "
                         f"than tensors and plain containers ({weights_only_reason(e)}); a last.pt of this "
                         "trainer holds none: remove it to start the run again") from None
    except Exception as e:  # noqa: BLE001 - truncated, corrupt, not a torch file
        raise ValueError(f"--resume {path}: not a readable checkpoint ({type(e).__name__}: {first_line(e)}); "
                         "remove it to start the run again, or restore it") from None
    if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
        got = ckpt.get("version") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: checkpoint version {got!r}, expected {CHECKPOINT_VERSION}")
    return ckpt


def init_weights(path, cfg: Config, model: torch.nn.Module, device) -> dict:
    """The model weights of checkpoint ``path`` for a warm start of ``model`` (config ``cfg``).

    Loaded with ``weights_only=True`` (a file from elsewhere cannot run code); fp16 weights of a
    shipped checkpoint are cast back to the model's dtypes. The model configs must agree except
    in the keys that shape no parameter (the observed point count, dropout, RANSAC settings).
    """
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable or unsafe file
        raise ValueError(f"--init {path}: not a readable checkpoint or not weights only "
                         f"({type(e).__name__}: {weights_only_reason(e)})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"--init {path}: not an ssp_pose checkpoint (no 'model' and 'config')")
    mine = {k: v for k, v in cfg.to_dict()["model"].items() if k not in _FREE_MODEL_KEYS}
    stored = drop_removed_options(ckpt["config"], f"--init {path}: config")
    theirs = {k: v for k, v in stored.get("model", {}).items() if k not in _FREE_MODEL_KEYS}
    # A key the checkpoint's code did not have yet takes its default (the function it had).
    theirs = {**{k: v for k, v in Config().to_dict()["model"].items() if k not in _FREE_MODEL_KEYS}, **theirs}
    diff = config_diff(mine, theirs)
    if diff:
        raise ValueError(f"--init {path}: its model config differs ({'; '.join(diff)})")
    reference = model.state_dict()
    state = ckpt["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"--init {path}: 'model' is not a state dict of tensors")
    wrong = [f"{k} {tuple(v.shape)} (model: {tuple(reference[k].shape)})" for k, v in state.items()
             if k in reference and v.shape != reference[k].shape]
    if wrong:
        raise ValueError(f"--init {path}: its state dict does not fit the model: tensor shapes differ: "
                         f"{'; '.join(wrong[:3])}{' ...' if len(wrong) > 3 else ''}")
    return {k: v.to(reference[k].dtype) if k in reference else v for k, v in state.items()}
