"""simdata.shapes and simdata.prior: the NOCS frame, variety, determinism, splits, physics parts."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from simdata import categories, prior, shapes

NAMES = list(categories.NAMES)
SEEDS = (0, 1, 2)
REFERENCE = "../shared/reference/spd_mean_points_emb.npy"


def _surface(mesh: trimesh.Trimesh, n: int = 2000, seed: int = 0) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


@pytest.fixture(scope="module")
def instances():
    return {name: [shapes.generate(name, s) for s in SEEDS] for name in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_nocs_normalisation(instances, name):
    for inst in instances[name]:
        lo, hi = inst.mesh.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 1e-6
        np.testing.assert_allclose(inst.size_m, inst.scale_m * (hi - lo))
        assert inst.category == name and inst.class_id == categories.get(name).class_id


@pytest.mark.parametrize("name", NAMES)
def test_watertight_outward_normals(instances, name):
    for inst in instances[name]:
        assert inst.mesh.is_watertight, f"{inst.instance_id} is not watertight"
        assert inst.mesh.is_winding_consistent
        assert inst.mesh.volume > 0, "normals point inward"


@pytest.mark.parametrize("name", NAMES)
def test_sizes_in_category_range(name):
    cat = categories.get(name)
    lo, hi = cat.diag_range_m
    diags = np.array([shapes.generate(name, s).scale_m for s in range(30)])
    assert np.all((diags >= lo) & (diags <= hi)), diags
    # centred on the REAL275 mean size: the median diagonal is within 25% of the mean box diagonal
    assert abs(np.median(diags) / cat.mean_diag_m - 1.0) < 0.25
    assert diags.std() > 0.03 * diags.mean(), "no size variety"


@pytest.mark.parametrize("name", NAMES)
def test_intra_class_variety_beyond_scale(name):
    # Different seeds give different shapes, not one primitive with a random scale: the NOCS aspect
    # ratios (scale removed) must vary.
    ext = np.array([shapes.generate(name, s).mesh.extents for s in range(12)])
    assert np.ptp(ext, axis=0).max() > 0.05


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_identical(name):
    a, b = shapes.generate(name, 7), shapes.generate(name, 7)
    assert a.instance_id == b.instance_id
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    assert a.params == b.params
    c = shapes.generate(name, 8)
    assert c.instance_id != a.instance_id


@pytest.mark.parametrize("name", NAMES)
def test_splits_disjoint(name):
    ids = {split: {shapes.generate(name, s, split).instance_id for s in range(20)} for split in shapes.SPLITS}
    params = {split: {repr(sorted(shapes.generate(name, s, split).params.items())) for s in range(20)}
              for split in shapes.SPLITS}
    for a in shapes.SPLITS:
        for b in shapes.SPLITS:
            if a < b:
                assert not ids[a] & ids[b]
                assert not params[a] & params[b], f"{a} and {b} share an instance"


@pytest.mark.parametrize("name", NAMES)
def test_collision_parts_convex(name):
    inst = shapes.generate(name, 0)
    parts = inst.collision_parts
    assert len(parts) >= 1
    for part in parts:
        assert part.is_convex and part.is_watertight
    # the parts cover the object: their union's bounds match the mesh bounds
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    np.testing.assert_allclose(lo, inst.mesh.bounds[0], atol=0.05)
    np.testing.assert_allclose(hi, inst.mesh.bounds[1], atol=0.05)


def _chamfer(a, b):
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()


def _sampling_floor(mesh):
    """Chamfer between two independent surface samples of the same mesh: the resolution of the check."""
    return _chamfer(_surface(mesh, seed=0), _surface(mesh, seed=1))


@pytest.mark.parametrize("name", [n for n in NAMES if categories.get(n).symmetry == "rotational"])
def test_rotational_categories_invariant_about_y(instances, name):
    for inst in instances[name]:
        rot = Rotation.from_euler("y", 73, degrees=True).as_matrix()
        moved = _chamfer(_surface(inst.mesh, seed=0), _surface(inst.mesh, seed=1) @ rot.T)
        assert moved < 1.2 * _sampling_floor(inst.mesh)


@pytest.mark.parametrize("name", ["laptop", "mug"])
def test_reflection_invariant_z(instances, name):
    for inst in instances[name]:
        mirrored = _chamfer(_surface(inst.mesh, seed=0), _surface(inst.mesh, seed=1) * [1, 1, -1])
        assert mirrored < 1.2 * _sampling_floor(inst.mesh)


def test_camera_not_symmetric(instances):
    for inst in instances["camera"]:
        mirrored = _chamfer(_surface(inst.mesh, seed=0), _surface(inst.mesh, seed=1) * [-1, 1, 1])
        assert mirrored > 2.0 * _sampling_floor(inst.mesh)  # the lens side is not the back


def test_mug_handle_on_plus_x_and_body_shift(instances):
    for inst in instances["mug"]:
        handle = inst.part_mask("handle")
        assert handle.any(), "the mug has no handle faces"
        centres = inst.mesh.triangles_center
        assert centres[handle, 0].mean() > 0.15
        assert abs(centres[handle, 2].mean()) < 0.05
        # SPD mug_meta: the body axis moves to x = z = 0 and the shifted model has box diagonal 1
        body = inst.mesh.vertices[np.unique(inst.mesh.faces[~inst.part_mask("handle")])]
        shifted = inst.body_scale * (body + inst.body_shift)
        assert abs((shifted[:, 0].max() + shifted[:, 0].min()) / 2) < 0.01
        full = inst.body_scale * (inst.mesh.vertices + inst.body_shift)
        assert abs(np.linalg.norm(2 * np.abs(full).max(axis=0)) - 1.0) < 1e-6


def test_laptop_base_and_camera_lens_toward_plus_x(instances):
    for inst in instances["laptop"]:
        v = inst.mesh.vertices
        low = v[v[:, 1] < v[:, 1].min() + 0.05]  # the base slab lies at the bottom
        high = v[v[:, 1] > v[:, 1].max() - 0.05]  # the screen's top edge
        assert low[:, 0].mean() > high[:, 0].mean()
    for inst in instances["camera"]:
        lens = inst.part_mask("lens")
        assert lens.any()
        centres, area = inst.mesh.triangles_center, inst.mesh.area_faces
        lens_x = np.average(centres[lens, 0], weights=area[lens])
        body = inst.part_mask("body")
        assert lens_x > np.average(centres[body, 0], weights=area[body]) + 0.05
        assert inst.mesh.vertices[inst.mesh.faces[lens]][..., 0].max() > inst.mesh.bounds[1, 0] - 1e-6


def _bbox_centre(points):
    return points - (points.max(0) + points.min(0)) / 2


@pytest.fixture(scope="module")
def spd_reference(request):
    from pathlib import Path

    path = Path(request.config.rootpath) / REFERENCE
    if not path.exists():
        pytest.skip(f"{path} not present (it lives in the shared folder beside the repository)")
    return np.load(path)


@pytest.mark.parametrize("name", NAMES)
def test_prior_frame_agrees_with_spd(spd_reference, name):
    """Our mean shape is nearer SPD's row as it stands than turned 180° about y, mirrored in x or on its side."""
    cid = categories.get(name).class_id
    ours = _bbox_centre(prior.load_prior()[cid - 1].astype(np.float64))
    ref = _bbox_centre(spd_reference[cid - 1])
    d = _chamfer(ours, ref)
    turned = ref @ Rotation.from_euler("y", 180, degrees=True).as_matrix().T
    side = ref @ Rotation.from_euler("x", 90, degrees=True).as_matrix().T
    assert d < _chamfer(ours, side)
    if categories.get(name).symmetry != "rotational":  # for a body of revolution these coincide
        assert d < _chamfer(ours, turned)
        assert d < _chamfer(ours, ref * [-1, 1, 1])


def test_prior_shape_and_rows_resemble_their_category():
    pri = prior.load_prior()
    assert pri.shape == (6, 1024, 3) and pri.dtype == np.float32
    samples = {
        name: [prior.instance_points(shapes.generate(name, 100 + s, "val"), 1024, s) for s in range(3)]
        for name in NAMES
    }
    for i, name in enumerate(NAMES):
        own = np.mean([_chamfer(pri[i], x) for x in samples[name]])
        for j, other in enumerate(NAMES):
            if j != i:
                assert own < np.mean([_chamfer(pri[j], x) for x in samples[name]]), (name, other)


def test_chamfer_barycentre_lowers_the_objective():
    rng = np.random.default_rng(0)
    samples = np.stack([rng.normal(size=(300, 3)) * [1, 2, 1] for _ in range(6)])
    init = samples[0][prior.farthest_point_sample(samples[0], 64)]
    mean = prior.chamfer_barycentre(samples, n_points=64, iterations=10)
    obj = lambda p: np.mean([prior.chamfer_sq(p, x) for x in samples])  # noqa: E731
    assert obj(mean) < obj(init)


@pytest.mark.parametrize(
    "call",
    [
        lambda: shapes.generate("teapot", 0),
        lambda: shapes.generate(3, 0),
        lambda: shapes.generate("can", 0, split="holdout"),
        lambda: shapes.generate("can", -1),
        lambda: shapes.generate("can", 1.5),
        lambda: shapes.generate("can", 0, params={"radius": -0.1}),
        lambda: shapes.generate("can", 0, params={"wings": 2}),
        lambda: shapes.generate("can", 0, params={"height": float("nan")}),
    ],
)
def test_bad_input_raises_value_error(call):
    with pytest.raises(ValueError):
        call()


def test_params_override_applies():
    inst = shapes.generate("can", 0, params={"radius": 0.04, "height": 0.12})
    assert inst.params["radius"] == 0.04
    np.testing.assert_allclose(inst.size_m[1], 0.12, rtol=1e-6)
