"""Tests for simdata.noise: measured noise statistics against the configured sensor model.

Scenes are planes rendered analytically with numpy (z = d / (n . ray)), so the true depth, normal
and incidence angle of every pixel are known independently of the code under test.
"""
import numpy as np
import pytest
from scipy import ndimage
from scipy.stats import norm

from simdata.noise import (
    DepthNoiseConfig,
    add_depth_noise,
    axial_sigma_m,
    estimate_normals,
)

H, W = 120, 160
# CAMERA25 intrinsics scaled to 160 x 120 (pixel centres: c' = (c + 0.5) / 4 - 0.5).
K = np.array([[577.5 / 4, 0, (319.5 + 0.5) / 4 - 0.5], [0, 577.5 / 4, (239.5 + 0.5) / 4 - 0.5], [0, 0, 1]])


def _rays(k=K, shape=(H, W)):
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(shape)], axis=-1)


def _plane(normal, z0, k=K, shape=(H, W)):
    """Depth, true incidence angle (rad) of the plane through (0, 0, z0) with camera-facing normal."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    rays = _rays(k, shape)
    d = n @ np.array([0.0, 0.0, z0])
    depth = d / (rays @ n)
    assert np.all(depth > 0)
    cos = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
    return depth, np.arccos(np.clip(cos, 0, 1))


# A 40-px-wide image (half field of view 8 deg) in which planes tilted up to ~80 deg stay in front.
K_NARROW = K.copy()
K_NARROW[0, 2] = 19.5
NARROW = (H, 40)


def _tilted_normal(phi_deg):
    phi = np.radians(phi_deg)
    return np.array([-np.sin(phi), 0.0, -np.cos(phi)])  # rotated about y, facing the camera


def test_all_components_off_leaves_depth_unchanged():
    depth, _ = _plane(_tilted_normal(40), 1.0)
    depth[40:60, 50:90] = 0.6  # a box in front: edges for the flying-pixel component
    depth[0:5, 0:5] = 0.0
    out = add_depth_noise(depth, K, np.random.default_rng(0), DepthNoiseConfig.only())
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, depth.astype(np.float32))


def test_estimate_normals_match_the_analytic_plane_normal():
    for phi in (0, 35, 70):
        n_true = _tilted_normal(phi)
        depth, _ = _plane(n_true, 0.8, K_NARROW, NARROW)
        n = estimate_normals(depth, K_NARROW)
        err = np.degrees(np.arccos(np.clip(n @ n_true, -1, 1)))
        assert err.max() < 0.5, (phi, err.max())
    # Up to a depth discontinuity, each side keeps its own normal (one-sided differences).
    depth, _ = _plane([0, 0, -1.0], 1.0)
    depth[:, 80:] = 0.6
    n = estimate_normals(depth, K)
    np.testing.assert_allclose(n[:, 78:82], np.broadcast_to([0, 0, -1.0], (H, 4, 3)), atol=1e-9)


@pytest.mark.parametrize("z", [0.5, 1.0, 2.0, 3.0])
def test_axial_sigma_on_fronto_parallel_planes_matches_nguyen(z):
    depth, theta = _plane([0, 0, -1.0], z)
    out = add_depth_noise(depth, K, np.random.default_rng(1), DepthNoiseConfig.only("axial_noise"))
    resid = out.astype(np.float64) - depth
    # Independent expectation: Nguyen's formula written out here, with the analytic incidence.
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(z) * theta**2 / (np.pi / 2 - theta) ** 2
    expected = np.sqrt(np.mean(sigma**2))
    assert resid.std() == pytest.approx(expected, rel=0.05)
    assert abs(resid.mean()) < 4 * expected / np.sqrt(resid.size)
    assert np.std(resid / sigma) == pytest.approx(1.0, rel=0.05)


def test_grazing_term_increases_sigma_with_incidence_angle():
    z0 = 1.0
    measured = []
    for phi in (0, 60, 70, 78):
        depth, theta = _plane(_tilted_normal(phi), z0, K_NARROW, NARROW)
        out = add_depth_noise(depth, K_NARROW, np.random.default_rng(2), DepthNoiseConfig.only("axial_noise"))
        resid = out.astype(np.float64) - depth
        th = np.minimum(theta, np.radians(80))
        sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2 + 0.0001 / np.sqrt(depth) * th**2 / (np.pi / 2 - th) ** 2
        # Per pixel the residual is N(0, sigma(z, theta)): the normalised residual has unit spread.
        assert np.std(resid / sigma) == pytest.approx(1.0, rel=0.1), phi
        measured.append(resid.std())
        assert measured[-1] == pytest.approx(np.sqrt(np.mean(sigma**2)), rel=0.1), phi
    assert all(b > a for a, b in zip(measured, measured[1:])), measured
    # At 78 deg the grazing term dominates: > 2x the fronto-parallel sigma.
    assert measured[-1] > 2 * measured[0]


def test_axial_sigma_helper_and_scale():
    cfg = DepthNoiseConfig(axial_scale=2.0)
    assert axial_sigma_m(1.0, 0.0, cfg) == pytest.approx(2 * (0.0012 + 0.0019 * 0.36))


def test_quantisation_lands_on_the_disparity_grid():
    depth, _ = _plane(_tilted_normal(50), 1.2)
    cfg = DepthNoiseConfig.only("quantisation", baseline_m=0.075, subpixel=8)
    out = add_depth_noise(depth, K, np.random.default_rng(3), cfg).astype(np.float64)
    fb = K[0, 0] * 0.075
    steps = fb * 8 / out  # disparity in 1/8 px: an integer everywhere
    np.testing.assert_allclose(steps, np.rint(steps), atol=2e-3)
    # Nearest grid value: the true disparity is within half a step.
    d_true = fb * 8 / depth
    assert np.max(np.abs(steps - d_true)) <= 0.5 + 1e-3
    # Coarser quantisation (k = 1) gives fewer distinct depths.
    coarse = add_depth_noise(depth, K, np.random.default_rng(3), DepthNoiseConfig.only("quantisation", subpixel=1))
    assert len(np.unique(coarse)) < len(np.unique(out.astype(np.float32)))


def test_grazing_dropout_follows_the_configured_ramp():
    k = K_NARROW
    depth, theta = _plane(_tilted_normal(77), 0.5, k, NARROW)
    cfg = DepthNoiseConfig.only("grazing_dropout", grazing_start_deg=70, grazing_full_deg=85, grazing_max_prob=0.9)
    out = add_depth_noise(depth, k, np.random.default_rng(4), cfg)
    p = np.clip((np.degrees(theta) - 70) / 15, 0, 1) * 0.9
    inner = np.zeros_like(p, bool)
    inner[1:-1, 1:-1] = True
    assert np.mean(out[inner] == 0) == pytest.approx(p[inner].mean(), rel=0.1)
    kept = out > 0
    np.testing.assert_array_equal(out[kept], depth.astype(np.float32)[kept])
    # A fronto-parallel plane loses nothing.
    flat, _ = _plane([0, 0, -1.0], 0.5)
    assert np.all(add_depth_noise(flat, K, np.random.default_rng(4), cfg) > 0)


def test_hole_fraction_and_blobs():
    depth, _ = _plane([0, 0, -1.0], 1.0)
    for fraction in (0.02, 0.1):
        cfg = DepthNoiseConfig.only("holes", hole_fraction=fraction, hole_blob_sigma_px=3.0)
        out = add_depth_noise(depth, K, np.random.default_rng(5), cfg)
        holes = out == 0
        assert holes.mean() == pytest.approx(fraction, rel=0.1)
        _, n_blobs = ndimage.label(holes)
        assert n_blobs < holes.sum() / 8  # blobs, not scattered pixels
        np.testing.assert_array_equal(out[~holes], depth.astype(np.float32)[~holes])


def _step_scene():
    depth, _ = _plane([0, 0, -1.0], 1.0)
    depth[40:80, 50:110] = 0.6  # a fronto-parallel box in front of a wall
    fg = np.zeros((H, W), bool)
    fg[40:80, 50:110] = True
    # Independent edge set: pixels with a 4-neighbour on the other side of the jump.
    other = np.zeros_like(fg)
    for axis in (0, 1):
        for shift in (1, -1):
            rolled = np.roll(fg, shift, axis=axis)
            other |= rolled != fg
    return depth, other


def test_flying_pixels_only_at_discontinuities():
    depth, edge = _step_scene()
    cfg = DepthNoiseConfig.only("flying_pixels", flying_prob=1.0, flying_width_px=1, flying_min_jump_m=0.05)
    out = add_depth_noise(depth, K, np.random.default_rng(6), cfg).astype(np.float64)
    changed = np.abs(out - depth) > 1e-6
    assert changed.any()
    assert not np.any(changed & ~edge)
    assert changed[edge].mean() > 0.99
    assert np.all((out[changed] >= 0.6 - 1e-6) & (out[changed] <= 1.0 + 1e-6))
    cfg_half = DepthNoiseConfig.only("flying_pixels", flying_prob=0.5)
    out_half = add_depth_noise(depth, K, np.random.default_rng(6), cfg_half)
    frac = np.mean(np.abs(out_half - depth)[edge] > 1e-6)
    assert frac == pytest.approx(0.5, abs=0.08)
    # A tilted plane without jumps (neighbour steps < 1 cm) is untouched.
    tilted, _ = _plane(_tilted_normal(30), 1.0)
    np.testing.assert_array_equal(add_depth_noise(tilted, K, np.random.default_rng(6), cfg), tilted.astype(np.float32))


def test_lateral_jitter_flips_edge_pixels_as_predicted():
    # Vertical stripes, 10 px wide, alternating 0.8 / 1.2 m: every column edge is a step.
    _, theta = _plane([0, 0, -1.0], 1.0)
    cols = np.arange(W)
    stripe = (cols // 10) % 2
    depth = np.where(stripe[None, :] == 0, 0.8, 1.2) * np.ones((H, 1))
    cfg = DepthNoiseConfig.only("lateral_jitter")
    out = add_depth_noise(depth, K, np.random.default_rng(7), cfg)
    assert set(np.unique(out)) <= {np.float32(0.8), np.float32(1.2)}  # no invented depths
    flipped = (out != depth.astype(np.float32)).sum()
    # Independent prediction: a pixel at column u reads column round(u + du), du ~ N(0, s^2),
    # s = 0.8 + 0.035 theta / (pi/2 - theta); its value changes when that column lies in a
    # neighbouring stripe (the nearest ones dominate; clipping at the image border keeps the value).
    s = 0.8 + 0.035 * theta / (np.pi / 2 - theta)
    u = cols[None, :] * np.ones((H, 1))
    start = (cols // 10) * 10
    left_gap = (u - start[None, :]) + 0.5  # distance to the stripe's left boundary (px)
    right_gap = (start[None, :] + 10 - u) - 0.5
    p = np.where(start[None, :] > 0, norm.sf(left_gap / s), 0.0)
    p += np.where(start[None, :] + 10 < W, norm.sf(right_gap / s), 0.0)
    assert flipped == pytest.approx(p.sum(), rel=0.1)
    # A single fronto-parallel plane of constant depth is unchanged by lateral jitter.
    flat = np.full((H, W), 0.9)
    np.testing.assert_array_equal(add_depth_noise(flat, K, np.random.default_rng(7), cfg), flat.astype(np.float32))


def test_range_limits():
    depth, _ = _plane(_tilted_normal(50), 1.0)
    cfg = DepthNoiseConfig.only("range_limits", min_depth_m=0.8, max_depth_m=1.5)
    out = add_depth_noise(depth, K, np.random.default_rng(8), cfg)
    outside = (depth < 0.8) | (depth > 1.5)
    assert outside.any() and (~outside).any()
    assert np.all(out[outside] == 0)
    np.testing.assert_array_equal(out[~outside], depth.astype(np.float32)[~outside])


def test_full_model_is_deterministic_and_seed_dependent():
    depth, _ = _step_scene()
    a = add_depth_noise(depth, K, np.random.default_rng(9))
    b = add_depth_noise(depth, K, np.random.default_rng(9))
    c = add_depth_noise(depth, K, np.random.default_rng(10))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert depth.dtype == np.float64 and np.all(depth > 0)  # input untouched
    valid = a > 0
    assert 0.9 < valid.mean() < 1.0
    assert np.abs(a[valid] - depth[valid]).mean() < 0.01


def test_switching_a_component_off_does_not_change_the_others_draws():
    depth, _ = _plane([0, 0, -1.0], 1.0)
    base = DepthNoiseConfig.only("axial_noise", "holes")
    a = add_depth_noise(depth, K, np.random.default_rng(11), base)
    b = add_depth_noise(depth, K, np.random.default_rng(11), DepthNoiseConfig.only("axial_noise"))
    keep = a > 0
    np.testing.assert_array_equal(a[keep], b[keep])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"axial_base_m": -0.001},
        {"grazing_start_deg": 80, "grazing_full_deg": 70},
        {"hole_fraction": 1.5},
        {"subpixel": 0},
        {"min_depth_m": 2.0, "max_depth_m": 1.0},
        {"flying_prob": 2.0},
        {"holes": "yes"},
        {"baseline_m": 0.0},
    ],
)
def test_bad_depth_config_raises_naming_the_field(kwargs):
    with pytest.raises(ValueError) as err:
        DepthNoiseConfig(**kwargs)
    assert any(name in str(err.value) for name in kwargs)


def test_config_from_dict_round_trip_and_unknown_key():
    cfg = DepthNoiseConfig.from_dict({"hole_fraction": 0.05, "subpixel": 4})
    assert cfg.hole_fraction == 0.05 and DepthNoiseConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="holefraction"):
        DepthNoiseConfig.from_dict({"holefraction": 0.05})


def test_bad_depth_input_raises():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="depth_m"):
        add_depth_noise(np.zeros((4, 4, 1)), K, rng)
    with pytest.raises(ValueError, match="depth_m"):
        add_depth_noise(np.full((4, 4), -1.0), K, rng)
    with pytest.raises(ValueError, match="depth_m"):
        add_depth_noise(np.zeros((4, 4), np.uint16), K, rng)
    with pytest.raises(ValueError, match="K"):
        add_depth_noise(np.ones((4, 4)), np.eye(2), rng)
