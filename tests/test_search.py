"""Rotation search of unsure estimates (ssp_pose.search): the turn helper against its definition,
the direction lattice's coverage, and the search on a stand-in network that - like the trained one on
lying objects - recognises an elongated body only when it stands along "up"."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ssp_pose.geometry import rot_mat_y_first, rotation_onto
from ssp_pose.search import search_lines, search_uncertain, sphere_directions

BOTTLE, CAMERA, LAPTOP = 0, 2, 4  # category indices: rotationally symmetric, not symmetric (two)


def test_rotation_onto_takes_d_onto_u_by_the_angle_between_them():
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    u = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    d[0], d[1] = -2.0 * u[0], 3.0 * u[1]  # opposite and parallel
    R = rotation_onto(d, u)
    dn, un = d / d.norm(dim=1, keepdim=True), u / u.norm(dim=1, keepdim=True)
    assert torch.allclose((R @ dn[:, :, None])[..., 0], un, atol=1e-9)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=R.dtype), atol=1e-9)
    angle = np.degrees(Rotation.from_matrix(R.numpy()).magnitude())
    between = np.degrees(np.arccos(np.clip((dn * un).sum(1).numpy(), -1, 1)))
    assert np.allclose(angle, between, atol=1e-6)  # the smallest turn, none about u on top
    with pytest.raises(ValueError):
        rotation_onto(d, u[:3])


def test_rotation_onto_is_exact_in_float32_for_nearly_opposite_directions():
    gen = torch.Generator().manual_seed(0)
    u = torch.nn.functional.normalize(torch.randn(2000, 3, dtype=torch.float64, generator=gen), dim=1)
    p = torch.nn.functional.normalize(torch.cross(u, torch.randn(2000, 3, dtype=torch.float64, generator=gen),
                                                  dim=1), dim=1)
    d = (-u * math.cos(2e-6) + p * math.sin(2e-6)).float()
    R = rotation_onto(d, u.float())
    assert R.dtype == torch.float32
    err = (R @ torch.nn.functional.normalize(d, dim=1)[..., None])[..., 0] - u.float()
    assert err.norm(dim=1).max() < 1e-5


def test_sphere_directions_cover_the_sphere():
    dirs = sphere_directions(48).double()
    assert dirs.shape == (48, 3) and torch.allclose(dirs.norm(dim=1), torch.ones(48, dtype=dirs.dtype))
    probe = torch.nn.functional.normalize(torch.randn(20000, 3, generator=torch.Generator().manual_seed(1),
                                                      dtype=torch.float64), dim=1)
    nearest = torch.rad2deg(torch.arccos((probe @ dirs.T).max(dim=1).values.clamp(-1, 1)))
    assert nearest.max() < 25.0  # every direction within a search step of a candidate
    assert torch.equal(sphere_directions(48), sphere_directions(48))
    with pytest.raises(ValueError):
        sphere_directions(1)


def test_search_lines_cover_every_axis_line():
    lines = search_lines(24).double()
    assert lines.shape == (24, 3) and bool((lines[:, 2] > 0).all())
    probe = torch.nn.functional.normalize(torch.randn(20000, 3, generator=torch.Generator().manual_seed(2),
                                                      dtype=torch.float64), dim=1)
    nearest = torch.rad2deg(torch.arccos((probe @ lines.T).abs().max(dim=1).values.clamp(-1, 1)))
    assert nearest.max() < 25.0  # a line and its opposite direction are one candidate


def lying_body(axis, centre, n=400, seed=0):
    """(1, n, 3) points of a rod along unit ``axis`` (half length 0.1 m, radius 0.02 m) about
    ``centre``, three times denser on its -axis half (a bottle's body against its neck)."""
    rng = np.random.default_rng(seed)
    s = np.concatenate([rng.uniform(-0.1, 0.0, 3 * n // 4), rng.uniform(0.0, 0.1, n - 3 * n // 4)])
    perp = np.linalg.svd(axis[None])[2][1:]
    phi = rng.uniform(0, 2 * np.pi, n)
    pts = centre + s[:, None] * axis + 0.02 * (np.cos(phi)[:, None] * perp[0] + np.sin(phi)[:, None] * perp[1])
    return torch.as_tensor(pts[None], dtype=torch.float32)


class UprightOnly:
    """Stand-in for the pose head: sees an elongated body's axis only within 20 degrees of ``up``
    (then r_y = the axis, signed towards up, confidence 0.9); otherwise answers ``up`` itself with
    confidence 0. The translation is the points' mean, the size fixed."""

    deform_head = None

    def __init__(self, up):
        self.up = torch.nn.functional.normalize(torch.as_tensor(up, dtype=torch.float32), dim=0)

    def forward_pose(self, points, category):
        centred = points - points.mean(dim=1, keepdim=True)
        axis = torch.linalg.svd(centred, full_matrices=False)[2][:, 0]
        axis = axis * torch.sign((axis * self.up).sum(-1, keepdim=True))
        seen = (axis * self.up).sum(-1) > math.cos(math.radians(20))
        r_y = torch.where(seen[:, None], axis, self.up.expand_as(axis))
        R = rot_mat_y_first(r_y, torch.tensor([[1.0, 0.3, 0.2]]).expand_as(r_y))
        return {"R": R, "t": points.mean(dim=1), "size": torch.full_like(r_y, 0.2), "r_y": r_y,
                "conf_y": torch.where(seen, 0.9, 0.0)}


def angle_deg(a, b):
    """Degrees between the lines of two vectors."""
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    return math.degrees(math.acos(min(1.0, abs(float(torch.dot(a, b) / a.norm() / b.norm())))))


def test_search_finds_the_axis_of_a_lying_body_and_recentres_it():
    up = torch.tensor([0.0, -0.8, 0.6])
    axis = np.array([0.9, 0.1, 0.42]) / np.linalg.norm([0.9, 0.1, 0.42])  # 88 degrees from up
    centre = np.array([0.05, 0.02, 0.7])
    pts = lying_body(axis, centre)
    model = UprightOnly(up)
    first = model.forward_pose(pts, torch.tensor([BOTTLE]))
    assert float(first["conf_y"][0]) == 0.0 and angle_deg(first["R"][0][:, 1], axis) > 80
    out = search_uncertain(model, pts, torch.tensor([BOTTLE]), first)
    assert bool(out["searched"][0])
    assert angle_deg(out["R"][0][:, 1], axis) < 2.0
    # the mean sits 2.5 cm towards the dense half; re-centred to the middle of the extent
    assert np.linalg.norm(first["t"][0].numpy() - centre) > 0.02
    assert np.linalg.norm(out["t"][0].numpy() - centre) < 0.006
    assert torch.equal(out["size"], first["size"])


def test_search_leaves_sure_estimates_and_non_symmetric_translations():
    up = torch.tensor([0.0, -1.0, 0.0])
    model = UprightOnly(up)
    upright = lying_body(up.numpy().astype(np.float64), np.array([0.0, 0.0, 0.6]), seed=1)
    lying = lying_body(np.array([1.0, 0.0, 0.0]), np.array([0.1, 0.0, 0.6]), seed=2)
    pts, cat = torch.cat([upright, lying, lying]), torch.tensor([BOTTLE, LAPTOP, CAMERA])
    first = model.forward_pose(pts, cat)
    out = search_uncertain(model, pts, cat, first)
    assert out["searched"].tolist() == [False, True, False]  # cameras are not searched
    for k in (0, 2):
        assert torch.equal(out["R"][k], first["R"][k]) and torch.equal(out["t"][k], first["t"][k])
    assert angle_deg(out["R"][1][:, 1], torch.tensor([1.0, 0.0, 0.0])) < 2.0
    assert torch.equal(out["t"][1], first["t"][1])  # only the symmetric are re-centred on the axis


def test_search_keeps_the_first_estimate_when_no_turn_is_surer():
    class NeverSure(UprightOnly):
        def forward_pose(self, points, category):
            out = super().forward_pose(points, category)
            out["conf_y"] = torch.zeros_like(out["conf_y"])
            return out

    pts = lying_body(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.6]))
    model = NeverSure(torch.tensor([0.0, -1.0, 0.0]))
    first = model.forward_pose(pts, torch.tensor([BOTTLE]))
    out = search_uncertain(model, pts, torch.tensor([BOTTLE]), first)
    assert not bool(out["searched"][0]) and torch.equal(out["R"], first["R"])


@pytest.mark.parametrize("category", [BOTTLE, LAPTOP])
def test_the_matching_branch_chooses_the_end(category):
    """Turned upright, both ends look upright to the pose head; the NOCS of the points (here exact)
    tell which one is +y, for a symmetric and a non-symmetric category."""
    up = torch.tensor([0.0, -0.8, 0.6])
    axis = np.array([0.3, 0.5, -0.81]) / np.linalg.norm([0.3, 0.5, -0.81])
    pts = lying_body(axis, np.array([0.0, 0.05, 0.8]), seed=3)
    base = UprightOnly(up)

    class WithNocs(UprightOnly):
        deform_head = object()  # the prior branch is there

        def forward_nocs(self, points, category, prior):
            R_true = rot_mat_y_first(torch.tensor(axis, dtype=torch.float32)[None],
                                     torch.tensor([[1.0, 0.0, 0.0]]))
            return {"nocs": (points - torch.tensor(np.array([0.0, 0.05, 0.8]), dtype=torch.float32)) @ R_true
                    / (0.2 * math.sqrt(3))}

    model = WithNocs(up)
    cat = torch.tensor([category])
    for flip in (1.0, -1.0):  # whichever end the search lands on
        model.up = base.up = flip * up
        first = base.forward_pose(pts, cat)
        out = search_uncertain(model, pts, cat, first, prior=torch.zeros(6, 16, 3))
        y = out["R"][0][:, 1]
        assert float(torch.dot(y, torch.tensor(axis, dtype=torch.float32))) > math.cos(math.radians(2))


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 150.0, 180.0])
def test_a_mugs_end_survives_a_turn_about_y_of_its_nocs(yaw_deg):
    """With the handle hidden both branches' turn about y is free: matching-branch NOCS turned
    about y (by up to a half-turn) against the exact pose must not make a half-turn about x or z
    look nearer (it did beyond about 150 degrees when mugs were compared in full)."""
    from simdata.prior import load_prior
    from ssp_pose.search import _choose_end

    C = load_prior()[5].astype(np.float64)  # the mug prior, as NOCS
    R_true = Rotation.random(random_state=4).as_matrix()
    t, size = np.array([0.0, 0.0, 0.6]), np.array([0.146, 0.083, 0.114])
    points = np.linalg.norm(size) * C @ R_true.T + t
    turned = C @ Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix().T

    class Matching:
        def forward_nocs(self, pts, cat, prior):
            return {"nocs": torch.tensor(turned[None])}

    R = _choose_end(Matching(), torch.tensor(points[None]), torch.tensor([5]), torch.tensor(R_true[None]),
                    torch.tensor(t[None]), torch.tensor(size[None]), torch.zeros(6, 8, 3, dtype=torch.float64),
                    torch.tensor([False]))
    assert np.allclose(R[0].numpy(), R_true, atol=1e-9)  # the estimate kept, not a half-turn
