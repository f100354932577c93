"""Configuration of SSP-Pose: the network, the loss and the training schedule, as dataclasses.

A run is described by one YAML file (``configs/*.yaml``, one per row of the paper's Table II plus
``tiny``) mapped onto :class:`Config`. Unknown keys are errors, not silently ignored, so that a typo
in a switch cannot turn an ablation into a different one.

The five ablation switches of Table II:

* ``model.direct``    - the pose regression head exists and gives the pose; otherwise the pose is
  solved from the predicted NOCS by Umeyama + RANSAC (SPD's post-processing).
* ``model.prior``     - the shape prior is encoded, deformed (deformation head) and matched
  (matching head) to give NOCS coordinates ``C = M (P_prior + D)``.
* ``loss.sym_loss``   - the symmetry-aware shape deformation loss (Eq. 8) and coordinate loss
  (Eq. 9); otherwise SPD's smooth-L1 correspondence loss on SPD's canonicalised NOCS.
* ``model.sym_recon`` - the reconstruction head and its symmetry reconstruction loss (Eq. 7).
* ``loss.removal``    - the inlier mask is predicted and supervised (L_mask) and the point-wise
  terms L_SP, L_con, L_recon are taken on GT inliers only.

The consistency loss L_con (Eq. 3-4) is on whenever both ``direct`` and ``prior`` are.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from simdata._config import check_keys as _check_keys


def _tuple_of_ints(value, where: str) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{where}: expected a non-empty list of positive integers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{where}: expected positive integers, got {value!r}")
        out.append(int(v))
    return tuple(out)


@dataclass
class ModelConfig:
    """Network switches and widths.

    ``gcn_widths`` are the output channels of the five 3D-GCN layers (surface conv, conv1,
    conv2, conv3, conv4; pooling by 4 after conv1 and conv3), as FS-Net / GPV-Pose's
    (128, 128, 256, 256, 512). ``pose_widths`` are GPV-Pose's rotation / translation-size head
    widths (1024, 256, 256): two point-wise layers, a max pool, one global layer.
    """

    direct: bool = True
    prior: bool = True
    sym_recon: bool = True
    n_points: int = 1024
    n_prior_points: int = 1024
    neighbor_num: int = 10
    support_num: int = 7
    pool_rate: int = 4
    gcn_widths: tuple[int, ...] = (128, 128, 256, 256, 512)
    pose_widths: tuple[int, int, int] = (1024, 256, 256)
    recon_widths: tuple[int, ...] = (512, 256, 128)
    deform_widths: tuple[int, ...] = (512, 256)
    match_widths: tuple[int, ...] = (512, 256)
    dropout: float = 0.2
    # Umeyama + RANSAC used by the rows without Direct (NOCS -> camera similarity transform).
    ransac_iterations: int = 128
    ransac_inlier_threshold: float | None = None  # NOCS units; None = SPD's 0.1 x NOCS diameter
    ransac_seed: int = 0

    def __post_init__(self):
        for name in ("gcn_widths", "pose_widths", "recon_widths", "deform_widths", "match_widths"):
            setattr(self, name, _tuple_of_ints(getattr(self, name), f"model.{name}"))
        if len(self.gcn_widths) != 5:
            raise ValueError(f"model.gcn_widths: expected 5 widths, got {self.gcn_widths}")
        if len(self.pose_widths) != 3:
            raise ValueError(f"model.pose_widths: expected 3 widths, got {self.pose_widths}")
        for name in ("direct", "prior", "sym_recon"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"model.{name}: expected true/false, got {getattr(self, name)!r}")
        for name in ("n_points", "n_prior_points", "neighbor_num", "support_num", "pool_rate",
                     "ransac_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"model.{name}: expected a positive integer, got {v!r}")
        if not (self.direct or self.prior):
            raise ValueError("model: at least one of direct and prior must be true "
                             "(without both there is no way to obtain a pose)")
        # After two poolings the graph must still have neighbours to convolve over.
        if self.n_points // (self.pool_rate ** 2) < 2 or self.n_prior_points // (self.pool_rate ** 2) < 2:
            raise ValueError(f"model: n_points={self.n_points} / n_prior_points={self.n_prior_points} "
                             f"too small for two poolings by {self.pool_rate}")
        thr = self.ransac_inlier_threshold
        if thr is not None and (isinstance(thr, bool) or not isinstance(thr, (int, float)) or not thr > 0):
            raise ValueError(f"model.ransac_inlier_threshold: expected a positive number or null, got {thr!r}")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"model.dropout: expected a value in [0, 1), got {self.dropout!r}")


@dataclass
class LossConfig:
    """Loss switches and weights.

    ``lambda_*`` are Eq. 10's (8, 10, 1, 1, 1). The SPD weights inside L_SP are SPD's
    ``train_deform.py`` values (corr 1.0, Chamfer 5.0, entropy 1e-4, deformation 0.01, smooth-L1
    threshold 0.1). ``conf_k`` is GPV-Pose's 13.7 in the confidence target exp(-k |r - r_gt|^2).
    ``recon_use_pred_pose`` switches Eq. 7's target from the GT pose (default, as GPV-Pose's
    analogous reconstruction loss) to the predicted pose.
    """

    sym_loss: bool = True
    removal: bool = True
    lambda_pose: float = 8.0
    lambda_sp: float = 10.0
    lambda_mask: float = 1.0
    lambda_recon: float = 1.0
    lambda_con: float = 1.0
    corr_wt: float = 1.0
    cd_wt: float = 5.0
    entropy_wt: float = 1e-4
    deform_wt: float = 0.01
    sym_shape_wt: float = 1.0
    corr_threshold: float = 0.1
    n_sym_rotations: int = 30
    conf_k: float = 13.7
    recon_use_pred_pose: bool = False

    def __post_init__(self):
        for name in ("sym_loss", "removal", "recon_use_pred_pose"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"loss.{name}: expected true/false, got {getattr(self, name)!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise ValueError(f"loss.{f.name}: expected a finite non-negative number, got {v!r}")
                setattr(self, f.name, float(v))
        if isinstance(self.n_sym_rotations, bool) or not isinstance(self.n_sym_rotations, int) \
                or self.n_sym_rotations < 1:
            raise ValueError(f"loss.n_sym_rotations: expected a positive integer, got {self.n_sym_rotations!r}")


@dataclass
class TrainConfig:
    """Training hyper-parameters of the paper (Sec. IV): Ranger, batch 32, lr 1e-4, 150 epochs,
    learning rate flat until 72 % of training then cosine-annealed; gradient-norm clip 5 as
    GPV-Pose's ``train.py``. ``steps_per_epoch`` follows GPV-Pose's ``train_steps`` = 1000."""

    batch_size: int = 32
    lr: float = 1e-4
    optimizer: str = "ranger"
    weight_decay: float = 0.0
    epochs: int = 150
    steps_per_epoch: int = 1000
    anneal_start: float = 0.72
    lr_final_factor: float = 0.0
    grad_clip: float = 5.0
    num_workers: int = 2
    seed: int = 0

    def __post_init__(self):
        for name in ("batch_size", "epochs", "steps_per_epoch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"train.{name}: expected a positive integer, got {v!r}")
        if self.optimizer not in ("ranger", "adam", "adamw"):
            raise ValueError(f"train.optimizer: expected 'ranger', 'adam' or 'adamw', got {self.optimizer!r}")
        for name in ("lr", "weight_decay", "anneal_start", "lr_final_factor", "grad_clip"):
            v = getattr(self, name)
            if v is None and name == "grad_clip":
                continue
            # YAML reads "1e-3" (no dot) as a string: refuse it instead of comparing strings
            if isinstance(v, (bool, str)) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"train.{name}: expected a number, got {v!r}")
            setattr(self, name, float(v))
        if not 0.0 <= self.anneal_start <= 1.0:
            raise ValueError(f"train.anneal_start: expected a fraction in [0, 1], got {self.anneal_start!r}")
        if not self.lr > 0:
            raise ValueError(f"train.lr: expected a positive number, got {self.lr!r}")
        if self.weight_decay < 0 or (self.grad_clip is not None and self.grad_clip < 0):
            raise ValueError("train.weight_decay and train.grad_clip must be non-negative")

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def lr_factor(self, step: int) -> float:
        """Multiplier of ``lr`` at optimiser step ``step`` (0-based): 1 until ``anneal_start`` of
        the total steps, then a half cosine down to ``lr_final_factor`` at the last step."""
        total = self.total_steps
        start = self.anneal_start * total
        if step < start:
            return 1.0
        progress = min(1.0, (step - start) / max(1.0, total - start))
        return self.lr_final_factor + (1.0 - self.lr_final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class Config:
    """A whole run: ``name``, the network, the loss and the training schedule."""

    name: str = "D"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.loss.sym_loss and not self.model.prior:
            raise ValueError("loss.sym_loss requires model.prior: the symmetry-aware terms act on "
                             "the deformed prior and the predicted NOCS")
        if self.loss.removal and not self.model.sym_recon:
            raise ValueError("loss.removal requires model.sym_recon: the inlier mask is predicted "
                             "by the reconstruction head")

    @property
    def use_consistency(self) -> bool:
        """L_con needs both a regressed pose and predicted NOCS."""
        return self.model.direct and self.model.prior

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        _check_keys(cls, data, "config")
        kwargs: dict[str, Any] = {}
        if "name" in data:
            kwargs["name"] = str(data["name"])
        for key, sub in (("model", ModelConfig), ("loss", LossConfig), ("train", TrainConfig)):
            part = data.get(key) or {}
            _check_keys(sub, part, f"config.{key}")
            kwargs[key] = sub(**part)
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "Config":
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"config file {path} does not exist")
        with open(path, "r", encoding="utf-8") as f:
            data = yaml.safe_load(f)
        if data is None:
            data = {}
        try:
            return cls.from_dict(data)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        def plain(v):
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return v
        return plain(dataclasses.asdict(self))

    def to_yaml(self, path: str | os.PathLike | None = None) -> str:
        """The config as YAML text; written atomically to ``path`` when given."""
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            from simdata.nocs_io import atomic_write_bytes

            atomic_write_bytes(path, text.encode("utf-8"))
        return text
