"""Configuration of SSP-Pose: the network, the loss and the training schedule, as dataclasses.

A run is described by one YAML file (``configs/*.yaml``, one per row of the paper's Table II plus
``tiny``) mapped onto :class:`Config`. Unknown keys are errors, not silently ignored, so that a typo
in a switch cannot turn an ablation into a different one.

The five ablation switches of Table II:

* ``model.direct``    - the pose regression head exists and gives the pose; otherwise the pose is
  solved from the predicted NOCS by Umeyama + RANSAC (SPD's post-processing).
* ``model.prior``     - the shape prior is encoded, deformed (deformation head) and matched
  (matching head) to give NOCS coordinates ``C = M (P_prior + D)``.
* ``loss.sym_loss``   - the symmetry-aware shape deformation loss (Eq. 7) and coordinate loss
  (Eq. 8); otherwise SPD's smooth-L1 correspondence loss on SPD's canonicalised NOCS.
* ``model.sym_recon`` - the reconstruction head and its symmetry reconstruction loss (Eq. 6).
* ``loss.removal``    - the inlier mask is predicted and supervised (L_mask) and the point-wise
  terms L_SP, L_con, L_recon are taken on GT inliers only.

The consistency loss L_con (Eq. 2-3) is on whenever both ``direct`` and ``prior`` are.
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from simdata.utils.atomic import atomic_write_text
from simdata.utils.checks import check_bool, check_choice, check_integer
from simdata.utils.config import bounded, check_bounds, check_keys


def _widths(value, where: str) -> tuple[int, ...]:
    """A non-empty list of positive layer widths, as a tuple."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{where} must be a non-empty list of positive integers, got {value!r}")
    return tuple(check_integer(v, f"{where}[{k}]", lo=1) for k, v in enumerate(value))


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
    n_points: int = bounded(1024, lo=1, integer=True)
    n_prior_points: int = bounded(1024, lo=1, integer=True)
    neighbor_num: int = bounded(10, lo=1, integer=True)
    support_num: int = bounded(7, lo=1, integer=True)
    pool_rate: int = bounded(4, lo=1, integer=True)
    gcn_widths: tuple[int, ...] = (128, 128, 256, 256, 512)
    pose_widths: tuple[int, int, int] = (1024, 256, 256)
    recon_widths: tuple[int, ...] = (512, 256, 128)
    deform_widths: tuple[int, ...] = (512, 256)
    match_widths: tuple[int, ...] = (512, 256)
    dropout: float = bounded(0.2, lo=0.0, hi=1.0, hi_open=True)
    # Umeyama + RANSAC used by the rows without Direct (NOCS -> camera similarity transform).
    ransac_iterations: int = bounded(128, lo=1, integer=True)
    # NOCS units; None = SPD's 0.1 x NOCS diameter
    ransac_inlier_threshold: float | None = bounded(None, lo=0.0, lo_open=True, optional=True)
    ransac_seed: int = bounded(0, lo=0, integer=True)

    def __post_init__(self):
        check_bounds(self, "model.")
        for name in ("direct", "prior", "sym_recon"):
            check_bool(getattr(self, name), f"model.{name}")
        for name in ("gcn_widths", "pose_widths", "recon_widths", "deform_widths", "match_widths"):
            setattr(self, name, _widths(getattr(self, name), f"model.{name}"))
        if len(self.gcn_widths) != 5:
            raise ValueError(f"model.gcn_widths: expected 5 widths, got {self.gcn_widths}")
        if len(self.pose_widths) != 3:
            raise ValueError(f"model.pose_widths: expected 3 widths, got {self.pose_widths}")
        if not (self.direct or self.prior):
            raise ValueError("model: at least one of direct and prior must be true "
                             "(without both there is no way to obtain a pose)")
        # After two poolings the graph must still have neighbours to convolve over.
        if self.n_points // (self.pool_rate ** 2) < 2 or self.n_prior_points // (self.pool_rate ** 2) < 2:
            raise ValueError(f"model: n_points={self.n_points} / n_prior_points={self.n_prior_points} "
                             f"too small for two poolings by {self.pool_rate}")

    def step_memory_bytes(self, batch: int) -> float:
        """A rough peak memory (bytes) of a training step on ``batch`` samples, to refuse sizes no
        machine here can hold before any work: the neighbour search's (B, N, N) float32 distance
        matrices over the observed and the prior points (twice: the matrix and ``topk``'s work)
        and the first graph convolution's (B, N, k, C) float32 neighbourhood features."""
        n, m = float(self.n_points), float(self.n_prior_points)
        return 8.0 * batch * (n * n + m * m) + 4.0 * batch * (n + m) * self.neighbor_num * max(self.gcn_widths)


@dataclass
class LossConfig:
    """Loss switches and weights.

    ``lambda_*`` are Eq. 9's (8, 10, 1, 1, 1). The SPD weights inside L_SP are SPD's
    ``train_deform.py`` values (corr 1.0, Chamfer 5.0, entropy 1e-4, deformation 0.01, smooth-L1
    threshold 0.1). ``conf_k`` is GPV-Pose's 13.7 in the confidence target exp(-k |r - r_gt|^2).
    ``recon_use_pred_pose`` switches Eq. 6's target from the GT pose (default, as GPV-Pose's
    analogous reconstruction loss) to the predicted pose.
    """

    sym_loss: bool = True
    removal: bool = True
    lambda_pose: float = bounded(8.0, lo=0.0)
    lambda_sp: float = bounded(10.0, lo=0.0)
    lambda_mask: float = bounded(1.0, lo=0.0)
    lambda_recon: float = bounded(1.0, lo=0.0)
    lambda_con: float = bounded(1.0, lo=0.0)
    corr_wt: float = bounded(1.0, lo=0.0)
    cd_wt: float = bounded(5.0, lo=0.0)
    entropy_wt: float = bounded(1e-4, lo=0.0)
    deform_wt: float = bounded(0.01, lo=0.0)
    sym_shape_wt: float = bounded(1.0, lo=0.0)
    corr_threshold: float = bounded(0.1, lo=0.0)
    n_sym_rotations: int = bounded(30, lo=1, integer=True)
    conf_k: float = bounded(13.7, lo=0.0)
    recon_use_pred_pose: bool = False

    def __post_init__(self):
        check_bounds(self, "loss.")
        for name in ("sym_loss", "removal", "recon_use_pred_pose"):
            check_bool(getattr(self, name), f"loss.{name}")


OPTIMIZERS = ("ranger", "adam", "adamw")
PRECISIONS = ("fp32", "bf16")


@dataclass
class TrainConfig:
    """Training hyper-parameters of the paper (Sec. IV): Ranger, batch 32, lr 1e-4, 150 epochs,
    learning rate flat until 72 % of training then cosine-annealed; gradient-norm clip 5 as
    GPV-Pose's ``train.py``. ``steps_per_epoch`` follows GPV-Pose's ``train_steps`` = 1000.

    Warm-up (not in the paper; GPV-Pose / RBP-Pose's ``flat_and_anneal`` scheduler has one): the
    factor rises linearly from ``warmup_factor`` to 1 over the first ``warmup_steps`` steps. The
    lengths are our choice: 1000 steps (< 1 % of the paper's schedule) by default, configs for
    short CPU runs use fewer; 0 turns it off.

    ``precision`` (ours, not the paper's): ``"bf16"`` runs the training forward under
    ``torch.autocast`` in bfloat16 (the matrix products; weights, optimiser and loss stay float32),
    ``"fp32"`` without it. Validation and inference run in float32 either way."""

    batch_size: int = bounded(32, lo=1, integer=True)
    lr: float = bounded(1e-4, lo=0.0, lo_open=True)
    optimizer: str = "ranger"
    weight_decay: float = bounded(0.0, lo=0.0)
    epochs: int = bounded(150, lo=1, integer=True)
    steps_per_epoch: int = bounded(1000, lo=1, integer=True)
    anneal_start: float = bounded(0.72, lo=0.0, hi=1.0)
    lr_final_factor: float = bounded(0.0, lo=0.0, hi=1.0)
    warmup_steps: int = bounded(1000, lo=0, integer=True)
    warmup_factor: float = bounded(0.001, lo=0.0, hi=1.0)
    grad_clip: float | None = bounded(5.0, lo=0.0, optional=True)  # None: no clipping
    num_workers: int = bounded(2, lo=0, integer=True)
    seed: int = bounded(0, lo=0, integer=True)
    precision: str = "fp32"

    def __post_init__(self):
        check_bounds(self, "train.")
        check_choice(self.optimizer, "train.optimizer", OPTIMIZERS)
        check_choice(self.precision, "train.precision", PRECISIONS)

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def lr_factor(self, step: int) -> float:
        """Multiplier of ``lr`` at optimiser step ``step`` (0-based): a linear warm-up from
        ``warmup_factor`` over ``warmup_steps``, 1 until ``anneal_start`` of the total steps, then
        a half cosine down to ``lr_final_factor`` at the last step."""
        total = self.total_steps
        start = self.anneal_start * total
        warm = 1.0
        if step < self.warmup_steps:
            warm = self.warmup_factor + (1.0 - self.warmup_factor) * step / self.warmup_steps
        if step < start:
            return warm
        progress = min(1.0, (step - start) / max(1.0, total - start))
        return warm * (self.lr_final_factor
                       + (1.0 - self.lr_final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress)))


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
        data = drop_removed_options(data)
        check_keys(cls, data, "config")
        kwargs: dict[str, Any] = {}
        if "name" in data:
            kwargs["name"] = str(data["name"])
        for key, sub in (("model", ModelConfig), ("loss", LossConfig), ("train", TrainConfig)):
            part = data.get(key) or {}
            check_keys(sub, part, f"config.{key}")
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
            atomic_write_text(path, text)
        return text


# --------------------------------------------------------------------------------------------
# Loading
#: Options that were removed, with the values at which they did nothing (None: any value, for an
#: option that acted only together with another removed one). A stored config (an older
#: checkpoint's, a run folder's) holding one at such a value reads as one without it; any other
#: value is refused with a message naming it.
REMOVED_OPTIONS: dict[tuple[str, str], tuple | None] = {
    ("model", "axis_sign"): (False,),  # the r_y direction logit
    ("loss", "axis_sign_wt"): None,  # its loss weight
}


def drop_removed_options(data: Any, where: str = "config") -> Any:
    """``data`` (a config dict) without the :data:`REMOVED_OPTIONS` it holds at a no-op value (a
    copy; other input is returned as it is, for the key checks to refuse). ValueError naming
    ``where.section.key`` for a removed option that was switched on."""
    if not isinstance(data, dict):
        return data
    out = dict(data)
    for (section, key), inert in REMOVED_OPTIONS.items():
        part = out.get(section)
        if not isinstance(part, dict) or key not in part:
            continue
        if inert is not None and not any(type(part[key]) is type(v) and part[key] == v for v in inert):
            raise ValueError(f"{where}.{section}.{key}: {part[key]!r}: this option was removed (it did not "
                             "pay; see CHANGELOG.md); a model trained with it cannot be loaded by this version")
        out[section] = {k: v for k, v in part.items() if k != key}
    return out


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
