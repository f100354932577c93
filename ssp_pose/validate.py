"""A fixed validation subset evaluated during training with the NOCS protocol.

The trainer (``--val-data ROOT --val-every N``) keeps the first ``max_frames`` frames of a split
in memory and, every N steps, runs the network's inference path on their ground-truth masks
(:class:`ssp_pose.infer.Predictor`, the same point sampling as ``scripts/eval.py``) and scores
the poses with :func:`ssp_pose.evaluate.evaluate`. The numbers go to ``log.csv`` (``val_*``
columns) and ``curves.png``, so a run shows whether more training would pay.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from simdata import nocs_io
from ssp_pose.data.dataset import load_intrinsics
from ssp_pose.config import Config
from ssp_pose.evaluate import evaluate, ground_truth_from_label

#: Summary metrics logged as ``val_<name>`` (percent, mean over the classes present).
METRICS = ("IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg5cm")


class ValidationSet:
    """The first ``max_frames`` frames of ``ROOT/{source}/{split}_list.txt``, in memory.

    Args: root, split (``val`` or ``test``), max_frames, source (``CAMERA``/``Real``).
    """

    def __init__(self, root, split: str = "val", max_frames: int = 60, source: str = "CAMERA"):
        self.root = Path(root)
        if max_frames < 1:
            raise ValueError(f"--val-frames: expected a positive integer, got {max_frames}")
        entries = nocs_io.read_list(self.root / source / f"{split}_list.txt")[:max_frames]
        if not entries:
            raise ValueError(f"--val-data {root}: {source}/{split}_list.txt lists no frames")
        self.K = load_intrinsics(self.root, source, None)
        self.frames = []
        for entry in entries:
            prefix = self.root / source / entry
            label = nocs_io.read_label(f"{prefix}_label.pkl")
            depth = nocs_io.read_depth(f"{prefix}_depth.png", not nocs_io.written_by_simdata(self.root))
            mask = nocs_io.read_mask(f"{prefix}_mask.png")
            ids = [int(i) for i in label["instance_ids"]]
            masks = np.stack([mask == i for i in ids]) if ids else np.zeros((0,) + mask.shape, bool)
            self.frames.append({"gt": ground_truth_from_label(label, f"{prefix}_label.pkl"),
                                "depth": depth, "masks": masks,
                                "class_ids": np.asarray(label["class_ids"], np.int64).reshape(len(ids))})

    def __len__(self) -> int:
        return len(self.frames)

    def evaluate(self, model: torch.nn.Module, cfg: Config, seed: int = 0) -> dict[str, float]:
        """``val_<metric>`` (percent) of ``model`` on the subset; the model's mode is restored."""
        from ssp_pose.infer import Predictor, predictions_to_nocs

        was_training = model.training
        predictor = Predictor.from_model(model, cfg, seed=seed, rotation_search=False, refine="none")  # the network alone
        results = []
        try:
            with torch.no_grad():
                for fr in self.frames:
                    rgb = np.zeros(fr["depth"].shape + (3,), np.uint8)  # SSP-Pose uses depth only
                    preds = predictor.predict(rgb, fr["depth"], fr["masks"], fr["class_ids"], self.K)
                    results.append({**fr["gt"], **predictions_to_nocs(preds)})
        finally:
            model.train(was_training)
        metrics = evaluate(results)
        return {f"val_{m}": (metrics.value(m) if metrics.value(m) is not None else float("nan"))
                for m in METRICS}
