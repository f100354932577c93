"""bf16 autocast training (``train.precision: bf16``): the forward outputs, the loss and the
gradients of the tiny config stay close to float32 eager's on the same weights and batch.

Tolerances (measured over three seeds at GPV-Pose's initialisation: outputs <= 0.3 %, loss
<= 0.6 %, gradient cosine 0.93-0.96, R <= 7.3 %): the regression outputs, NOCS, deformation and
inlier probabilities within 1 % (relative L2), the loss within 2 %, the gradient over all
parameters at cosine >= 0.9. R is looser (15 %): at initialisation the axis branches' outputs
are ~1e-3 long, so bf16 rounding turns their unit vectors by a few degrees (on the shipped
model's trained weights: median 0.17 deg, max 1.7 deg over 16 training samples)."""
import pytest
import torch

from test_model import CONFIGS, make_batch
from ssp_pose.config import Config
from ssp_pose.engine import autocast_forward
from ssp_pose.losses import ssp_pose_loss
from ssp_pose.model import SSPPose


def _run(net, batch, cfg, precision):
    torch.manual_seed(100)  # the same dropout draws (tiny has none) on both sides
    net.zero_grad()
    out = autocast_forward(net, batch, precision)
    terms = ssp_pose_loss(out, batch, cfg)
    terms["total"].backward()
    grads = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    return out, terms, grads


def _rel(a, b):
    return float((a.detach() - b.detach()).norm() / a.detach().norm())


@pytest.mark.parametrize("seed", [0, 1])
def test_bf16_autocast_outputs_and_gradients_are_close_to_fp32(seed):
    cfg = Config.from_yaml(CONFIGS / "tiny.yaml")
    torch.manual_seed(seed)
    net = SSPPose(cfg).train()
    batch = make_batch(b=8, n=cfg.model.n_points, m=cfg.model.n_prior_points, seed=seed)
    out32, terms32, g32 = _run(net, batch, cfg, "fp32")
    out16, terms16, g16 = _run(net, batch, cfg, "bf16")
    for key in ("t", "size", "nocs", "inlier_prob", "deltas", "mirrored"):
        assert out16[key].dtype == torch.float32, key
        assert _rel(out32[key], out16[key]) < 0.01, key
    assert _rel(out32["R"], out16["R"]) < 0.15
    assert abs(float(terms16["total"]) / float(terms32["total"]) - 1) < 0.02
    assert torch.isfinite(g16).all()
    assert float(torch.nn.functional.cosine_similarity(g32, g16, dim=0)) > 0.9


def test_bf16_autocast_runs_the_matrix_products_in_bf16():
    """Not a silent float32 run: inside the autocast forward the heads' layers see bfloat16."""
    cfg = Config.from_yaml(CONFIGS / "tiny.yaml")
    net = SSPPose(cfg).train()
    seen = []
    net.match_head.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    batch = make_batch(b=4, n=cfg.model.n_points, m=cfg.model.n_prior_points)
    autocast_forward(net, batch, "fp32")
    autocast_forward(net, batch, "bf16")
    assert seen == [torch.float32, torch.bfloat16]


def test_precision_is_checked():
    d = Config.from_yaml(CONFIGS / "tiny.yaml").to_dict()
    d["train"]["precision"] = "fp16"
    with pytest.raises(ValueError, match="train.precision"):
        Config.from_dict(d)
    assert Config.from_yaml(CONFIGS / "D_half.yaml").train.precision == "bf16"
    assert Config.from_yaml(CONFIGS / "D_cpu.yaml").train.precision == "fp32"
