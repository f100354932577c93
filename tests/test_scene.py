"""Scene sampling tests: physics resting states, no interpenetration, reproducibility, config."""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import pybullet as p  # noqa: E402
import pytest  # noqa: E402

from simdata import camera  # noqa: E402
from simdata.scene import SceneConfig, sample_camera_poses, sample_scene  # noqa: E402

# Cans only (the other generators are written in parallel); a pool of 2 instances keeps the
# convex decomposition cost (~1.5 s a can) bounded.
CFG = SceneConfig(categories=("can",), num_objects=(3, 5), num_distractors=(0, 0),
                  instances_per_category=2, p_upright=0.7, camera_distance_m=(0.4, 1.5))


@pytest.fixture(scope="module")
def cache():
    return {}


@pytest.fixture(scope="module")
def scenes(cache):
    return [sample_scene(np.random.default_rng(seed), "train", CFG, cache) for seed in (0, 1, 2)]


def _assert_resting(scene, max_objects):
    assert 1 <= len(scene.objects) <= max_objects
    assert [o.instance_id for o in scene.objects] == list(range(1, len(scene.objects) + 1))
    half = np.array(scene.support.size_m) / 2
    for obj in scene.objects:
        v = obj.world_vertices()
        lowest = v[:, 2].min() - scene.support.top_z_m
        assert abs(lowest) <= 5e-4, lowest  # resting on the table (gap snapped away)
        assert np.all(np.abs(v[:, :2]) < half)
        R = obj.pose_world[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def _assert_no_interpenetration(scene, tol=0.002):
    """Rebuild the settled scene in a fresh pybullet client (one static body per convex piece)
    and measure the closest distances: nothing penetrates deeper than ``tol``."""
    cid = p.connect(p.DIRECT)
    try:
        sx, sy = scene.support.size_m
        t = scene.support.thickness_m
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[sx / 2, sy / 2, t / 2], physicsClientId=cid)
        table = p.createMultiBody(0, box, basePosition=[0, 0, scene.support.top_z_m - t / 2],
                                  physicsClientId=cid)
        pieces = []
        for obj in scene.objects:
            s = obj.shape.scale_m
            for part in obj.shape.collision_parts:
                verts = (part.vertices * s) @ obj.pose_world[:3, :3].T + obj.pose_world[:3, 3]
                col = p.createCollisionShape(p.GEOM_MESH, vertices=verts.tolist(), physicsClientId=cid)
                pieces.append((obj.instance_id, p.createMultiBody(0, col, physicsClientId=cid)))
        for i, (ia, a) in enumerate(pieces):
            d = [pt[8] for pt in p.getClosestPoints(a, table, 0.0, physicsClientId=cid)]
            assert min(d, default=0.0) >= -tol
            for ib, b in pieces[i + 1:]:
                if ia != ib:
                    d = [pt[8] for pt in p.getClosestPoints(a, b, 0.0, physicsClientId=cid)]
                    assert min(d, default=0.0) >= -tol, (ia, ib, min(d))
    finally:
        p.disconnect(physicsClientId=cid)


def test_objects_rest_on_the_table(scenes):
    for scene in scenes:
        _assert_resting(scene, 5)
        assert scene.stats["settle_sim_s"] <= 5 * CFG.max_settle_time_s
        for obj in scene.objects:
            # A can rests upright or on its side, not balanced on a rim.
            up_z = abs(obj.pose_world[2, 1])
            assert up_z > 0.97 or up_z < 0.15, up_z


def test_no_interpenetration(scenes):
    for scene in scenes:
        _assert_no_interpenetration(scene)


def _shape(mesh, parts, part_names, pieces, category, class_id, scale_m, name):
    """A ShapeInstance built from trimesh primitives (NOCS normalisation computed here)."""
    from simdata.shapes import ShapeInstance

    lo, hi = mesh.bounds
    centre, diag = (lo + hi) / 2, np.linalg.norm(hi - lo)
    mesh = mesh.copy()
    mesh.apply_translation(-centre)
    mesh.apply_scale(1 / diag)
    nocs_pieces = []
    for piece in pieces:
        piece = piece.copy()
        piece.apply_translation(-centre)
        piece.apply_scale(1 / diag)
        nocs_pieces.append(piece)
    return ShapeInstance(category=category, class_id=class_id, instance_id=name, split="train", seed=0,
                         mesh=mesh, scale_m=scale_m, params={}, face_parts=parts, part_names=part_names,
                         material={}, convex_pieces=nocs_pieces)


def test_any_category_through_the_shape_cache():
    """Scenes are category-agnostic: a mug-like body + handle (two convex pieces) and box
    distractors, handed in through ``shape_cache``, settle with the same guarantees."""
    import trimesh

    cache = {}
    for i, (radius, height) in enumerate([(0.04, 0.09), (0.045, 0.1)]):
        body = trimesh.creation.cylinder(radius=radius, height=height, sections=32)
        body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # y up
        handle = trimesh.creation.box((0.03, 0.06, 0.012))
        handle.apply_translation((radius + 0.012, 0.0, 0.0))
        mesh = trimesh.util.concatenate([body, handle])
        parts = np.r_[np.zeros(len(body.faces)), np.ones(len(handle.faces))].astype(np.int32)
        diag = float(np.linalg.norm(mesh.extents))
        cache[("mug", "train", i)] = _shape(mesh, parts, ("body", "handle"), [body, handle], "mug", 6,
                                            diag, f"mug-like-{i}")
        box = trimesh.creation.box((0.05 + 0.02 * i, 0.03, 0.08))
        cache[("distractor", "train", i)] = _shape(box, np.zeros(12, np.int32), ("body",), [box],
                                                   "distractor", 0, float(np.linalg.norm(box.extents)),
                                                   f"box-{i}")
    cfg = SceneConfig(categories=("mug",), num_objects=(2, 3), num_distractors=(1, 2),
                      instances_per_category=2, distractor_pool=2)
    for seed in range(3):
        scene = sample_scene(np.random.default_rng(seed), "train", cfg, cache)
        _assert_resting(scene, 5)
        _assert_no_interpenetration(scene)
        assert {o.class_id for o in scene.objects} <= {0, 6}
        assert any(o.class_id == 6 for o in scene.objects)
        assert all(o.shape is cache[(o.shape.category, "train", int(o.shape.instance_id[-1]))]
                   for o in scene.objects)


def test_same_seed_gives_identical_scene_and_frame(cache):
    from simdata.render import Renderer

    a = sample_scene(np.random.default_rng(7), "train", CFG, cache)
    b = sample_scene(np.random.default_rng(7), "train", CFG, None)  # shapes generated afresh
    assert [o.shape.instance_id for o in a.objects] == [o.shape.instance_id for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        assert np.array_equal(oa.pose_world, ob.pose_world)
    assert a.lights == b.lights and a.support == b.support and a.background == b.background
    cams_a = sample_camera_poses(np.random.default_rng(3), a, 2, CFG)
    cams_b = sample_camera_poses(np.random.default_rng(3), b, 2, CFG)
    assert all(np.array_equal(x, y) for x, y in zip(cams_a, cams_b))
    with Renderer(160, 120, camera.scale_intrinsics(camera.CAMERA25_K, 0.25)) as r:
        fa = r.render(a, cams_a[0])
        fb = r.render(b, cams_b[0])
    for name in ("color", "depth_m", "instance", "nocs"):
        assert np.array_equal(getattr(fa, name), getattr(fb, name)), name
    c = sample_scene(np.random.default_rng(8), "train", CFG, cache)
    assert not np.array_equal(a.objects[0].pose_world, c.objects[0].pose_world)


def test_camera_poses_look_at_the_objects(scenes):
    scene = scenes[0]
    lo, hi = scene.objects_bounds()
    centre = (lo + hi) / 2
    poses = sample_camera_poses(np.random.default_rng(0), scene, 16, CFG)
    assert len(poses) == 16
    for T in poses:
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        dist = np.linalg.norm(T[:3, 3] - centre)
        assert 0.4 - CFG.lookat_jitter_m - 1e-9 <= dist <= 1.5 + CFG.lookat_jitter_m + 1e-9
        assert T[2, 3] > scene.support.top_z_m  # above the table
        uv = camera.project((camera.invert_rigid(T) @ np.r_[centre, 1.0])[None, :3], camera.CAMERA25_K)[0]
        assert 0 <= uv[0] < 640 and 0 <= uv[1] < 480
        assert T[2, 1] < 0  # image "down" points down in the world (small roll)
        elevation = np.degrees(np.arcsin(-T[2, 2]))  # the viewing direction points down
        assert CFG.elevation_deg[0] - 10 <= elevation <= CFG.elevation_deg[1] + 10


@pytest.mark.parametrize("kwargs, field", [
    ({"num_objects": (0, 3)}, "num_objects"),
    ({"num_objects": (2, 7)}, "num_objects"),
    ({"num_objects": (4, 2)}, "num_objects"),
    ({"num_distractors": (0, 13)}, "num_distractors"),
    ({"camera_distance_m": (1.0, 0.5)}, "camera_distance_m"),
    ({"elevation_deg": (10, 95)}, "elevation_deg"),
    ({"categories": ("spoon",)}, "categories"),
    ({"light_types": ("laser",)}, "light_types"),
    ({"support_type": "shelf"}, "support_type"),
    ({"background": "images"}, "background_dir"),
    ({"background": "images", "background_dir": "/nonexistent/dir"}, "background_dir"),
    ({"intrinsics": (577.5, 577.5, 700.0, 239.5)}, "intrinsics"),
    ({"image_width": 0}, "image_width"),
    ({"p_upright": 1.5}, "p_upright"),
    ({"timestep_s": 0.0}, "timestep_s"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**kwargs)


def test_config_mapping_and_yaml(tmp_path):
    import yaml

    cfg = SceneConfig(categories=("can", "mug"), num_objects=(2, 4), background="procedural")
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    assert SceneConfig.from_yaml(path) == cfg
    with pytest.raises(ValueError, match="num_objectz"):
        SceneConfig.from_dict({"num_objectz": (1, 2)})
    with pytest.raises(ValueError, match="split"):
        sample_scene(np.random.default_rng(0), "training", cfg)


def test_image_backgrounds_are_drawn_from_the_folder(tmp_path, cache):
    import cv2

    for name in ("a.png", "b.jpg"):
        cv2.imwrite(str(tmp_path / name), np.full((20, 30, 3), 128, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    cfg = SceneConfig(categories=("can",), num_objects=(1, 1), num_distractors=(0, 0),
                      instances_per_category=2, background="images", background_dir=str(tmp_path))
    seen = {sample_scene(np.random.default_rng(s), "train", cfg, cache).background.path for s in range(6)}
    assert seen <= {str(tmp_path / "a.png"), str(tmp_path / "b.jpg")} and len(seen) == 2


def test_bodies_keep_every_convex_piece_beyond_the_compound_limit(tmp_path):
    """pybullet drops compound children past 16; a bowl has more pieces, spread over fixed links."""
    import pybullet as pb

    from simdata import shapes
    from simdata.scene import MAX_COMPOUND_CHILDREN, convex_body_args

    bowl = shapes.generate("bowl", 0)
    assert len(bowl.collision_parts) > MAX_COMPOUND_CHILDREN
    names = []
    for k, piece in enumerate(bowl.collision_parts):
        names.append(str(tmp_path / f"{k}.obj"))
        piece.export(names[-1])
    c = pb.connect(pb.DIRECT)
    try:
        body = pb.createMultiBody(baseMass=1.0, **convex_body_args(c, names, bowl.scale_m), physicsClientId=c)
        links = range(-1, pb.getNumJoints(body, physicsClientId=c))
        kept = sum(len(pb.getCollisionShapeData(body, link, physicsClientId=c)) for link in links)
        assert kept == len(bowl.collision_parts)
        # the pieces stay where they belong: the body's box is the bowl's metric box
        lo = np.min([pb.getAABB(body, link, physicsClientId=c)[0] for link in links], axis=0)
        hi = np.max([pb.getAABB(body, link, physicsClientId=c)[1] for link in links], axis=0)
        np.testing.assert_allclose(hi - lo, bowl.size_m, atol=0.006)
    finally:
        pb.disconnect(c)
