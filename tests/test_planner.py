"""Grasp planner: templates land on the parts they name, fit the hand, respect obstacles/reach."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from grasp_env.planner import GraspPlanner, _laptop_screen, category_templates, mug_body_to_box
from grasp_env.robot import MAX_OPENING_M
from simdata import shapes

#: Test instances whose parts fit the Panda (can seed 7: 6.8 cm wide; the others any seed).
INSTANCES = {"can": 7, "bottle": 0, "bowl": 0, "mug": 0, "camera": 0, "laptop": 0}
Y_UP = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # NOCS y -> world z


@pytest.fixture(scope="module")
def planner():
    pl = GraspPlanner()
    yield pl
    pl.close()


def _world_pose(yaw_deg, t):
    R = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ Y_UP
    return R, np.asarray(t, dtype=np.float64)


def _part_vertices(shape, part):
    mask = shape.part_mask(part)
    if not mask.any():  # e.g. a part drawn under another name: the whole mesh
        mask = np.ones(len(shape.mesh.faces), bool)
    idx = np.unique(shape.mesh.faces[mask])
    return shape.mesh.vertices[idx] * shape.scale_m


def _surface_points(shape, part=None, n=30000):
    mesh = shape.metric_mesh()
    if part is not None:
        mesh = mesh.submesh([np.nonzero(shape.part_mask(part))[0]], append=True)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts)


@pytest.mark.parametrize("category", list(INSTANCES))
def test_planned_grasp_lands_on_its_part(planner, category):
    shape = shapes.generate(category, INSTANCES[category], split="test")
    R, t = _world_pose(30.0, [0.05, -0.04, 0.0])
    t = t + np.array([0, 0, shape.size_m[1] / 2])  # resting on the table
    result = planner.plan(category, R, t, shape.size_m)
    assert result.grasp is not None, f"{category}: {result.reason}"
    g = result.grasp
    # grasp point in the object's metric box frame, compared with the true mesh: on or inside the
    # surface (within 4 mm) and within 1.5 cm of the named part's bounding box
    c = R.T @ (g.position - t)
    mesh = shape.metric_mesh()
    near = bool(mesh.contains(c[None])[0]) or trimesh.proximity.closest_point(mesh, c[None])[1][0] < 0.004
    assert near, f"{category}: grasp point {c} is off the object"
    verts = _part_vertices(shape, g.part)
    lo, hi = verts.min(0) - 0.015, verts.max(0) + 0.015
    assert np.all(c >= lo) and np.all(c <= hi), f"{category}: grasp point {c} outside part {g.part} box"
    # In the grasp frame (x pad width, y closing axis, z approach): material lies between the
    # open fingers on both sides of the centre, and the fingers' open positions are free, so the
    # hand closes on what lies within its (<= 8 cm) gap.
    Rg = R.T @ g.rotation
    d = (_surface_points(shape) - c) @ Rg
    slab = (np.abs(d[:, 0]) < 0.01) & (d[:, 2] > -0.03) & (d[:, 2] < 0.011)
    half = g.opening_m / 2
    assert g.opening_m <= MAX_OPENING_M + 1e-9
    inside = slab & (np.abs(d[:, 1]) < half)
    assert (inside & (d[:, 1] < 0.004)).any() and (inside & (d[:, 1] > -0.004)).any(), \
        f"{category}: nothing between the fingers"
    fingers = slab & (np.abs(d[:, 1]) > half + 0.001) & (np.abs(d[:, 1]) < half + 0.015)
    assert not fingers.any(), f"{category}: a finger's open position is inside the object"
    assert np.ptp(d[inside, 1]) < MAX_OPENING_M


def test_symmetric_category_gets_every_angle(planner):
    shape = shapes.generate("can", 7, split="test")
    R, t = _world_pose(0.0, [0.0, 0.0, 0.07])
    top = [g for g in planner.candidates("can", R, t, shape.size_m) if g.template == "body_top"]
    closing = np.array([g.rotation[:, 1] for g in top])
    angles = np.unique(np.round(np.degrees(np.arctan2(closing[:, 1], closing[:, 0])) % 180, 3))
    assert len(angles) >= 6
    # a y-rotation of a symmetric object gives the same set of grasp positions
    R2 = R @ Rotation.from_euler("y", 17, degrees=True).as_matrix()
    pos1 = np.array([g.position for g in planner.candidates("can", R, t, shape.size_m)])
    pos2 = np.array([g.position for g in planner.candidates("can", R2, t, shape.size_m)])
    dist = np.linalg.norm(pos1[:, None] - pos2[None], axis=2).min(1)
    assert dist.max() < 0.02


def test_too_wide_and_unreachable(planner):
    R, t = _world_pose(0.0, [0.0, 0.0, 0.06])
    wide = planner.plan("can", R, t, [0.10, 0.12, 0.10])
    assert wide.grasp is None and wide.reason == "too_wide"
    far = planner.plan("can", R, [1.6, 0.0, 0.06], [0.06, 0.12, 0.06])
    assert far.grasp is None and far.reason == "unreachable"


def test_obstacle_changes_the_grasp(planner):
    R, t = _world_pose(0.0, [0.0, 0.0, 0.06])
    size = np.array([0.06, 0.12, 0.06])
    free = planner.plan("can", R, t, size).grasp
    # a box where the free grasp's fingers go (along its closing axis, beside the can)
    b = free.rotation[:, 1]
    obstacle = (np.eye(3), t + 0.055 * b, np.array([0.03, 0.03, 0.2]))
    blocked = planner.plan("can", R, t, size, obstacles=[obstacle]).grasp
    assert blocked is not None
    assert abs(blocked.rotation[:, 1] @ b) < 0.95 or blocked.template != free.template


def test_mug_body_centred_pose_converts_to_box():
    shape = shapes.generate("mug", 0, split="test")
    v = shape.mesh.vertices * shape.scale_m
    axis_x = -shape.body_shift[0] * shape.scale_m  # body axis, box frame (SPD's T0 = -offset)
    half_x = np.abs(v[:, 0] - axis_x).max()
    spd_size = np.array([2 * half_x, shape.size_m[1], shape.size_m[2]])
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    t_box = np.array([0.1, 0.2, 0.3])
    t_body = t_box + R @ np.array([axis_x, 0.0, 0.0])
    R2, t2, size2 = mug_body_to_box(R, t_body, spd_size)
    assert np.allclose(t2, t_box, atol=2e-3)
    assert np.allclose(size2, shape.size_m, atol=2e-3)


def test_laptop_opening_angle_from_box():
    errs = []
    for seed in range(6):
        shape = shapes.generate("laptop", seed, split="test")
        a, edge, _ = _laptop_screen(shape.size_m)
        errs.append(abs(np.degrees(a) - shape.params["opening_deg"]))
        # the estimated top edge lies on the screen part (within 3 cm)
        screen = _surface_points(shape, "screen")
        assert np.linalg.norm(screen - edge, axis=1).min() < 0.03
    assert np.median(errs) < 12.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="category"):
        category_templates("teapot", [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="size"):
        category_templates("can", [0.1, -0.1, 0.1])
    pl = GraspPlanner()
    try:
        with pytest.raises(ValueError, match="R"):
            pl.plan("can", np.ones((3, 3)), np.zeros(3), [0.06, 0.1, 0.06])
        with pytest.raises(ValueError, match="t"):
            pl.plan("can", np.eye(3), [0, np.nan, 0], [0.06, 0.1, 0.06])
    finally:
        pl.close()
