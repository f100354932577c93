"""Renderer tests: pixel-exact masks and NOCS maps, occlusion, the camera convention.

Small images (160 x 120, CAMERA25 intrinsics scaled by 1/4). The references are independent of
the renderer: analytic projections and trimesh ray casting / closest-point queries.
"""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from simdata import camera, shapes  # noqa: E402
from simdata.render import Renderer, load_background  # noqa: E402
from simdata.scene import Background, Light, Scene, SceneObject, SupportSurface  # noqa: E402
from simdata.shapes import ShapeInstance  # noqa: E402

W, H = 160, 120
K = camera.scale_intrinsics(camera.CAMERA25_K, 0.25)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H, K)
    yield r
    r.close()


def _nocs_shape(mesh: trimesh.Trimesh, scale_m: float, name: str, parts=None, part_names=("body",),
                category="distractor", class_id=0) -> ShapeInstance:
    """A ShapeInstance from any mesh: centred on its box, diagonal 1 (computed here, not by simdata)."""
    mesh = mesh.copy()
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / np.linalg.norm(hi - lo))
    rng = np.random.default_rng([ord(ch) for ch in name])
    mesh.visual.face_colors = np.tile(np.r_[rng.integers(40, 220, 3), 255], (len(mesh.faces), 1))
    return ShapeInstance(
        category=category, class_id=class_id, instance_id=name, split="test", seed=0, mesh=mesh,
        scale_m=scale_m, params={},
        face_parts=np.zeros(len(mesh.faces), np.int32) if parts is None else parts,
        part_names=part_names, material={"metallic": 0.0, "roughness": 0.6},
        convex_pieces=[trimesh.creation.box(extents=np.maximum(mesh.extents, 1e-3))],  # unused here
    )


def _mug_shape() -> ShapeInstance:
    """Cylinder body (y up) with a box handle toward +x, faces of part "handle" labelled 1."""
    body = trimesh.creation.cylinder(radius=0.4, height=1.0, sections=48)
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    handle = trimesh.creation.box((0.3, 0.6, 0.12))
    handle.apply_translation((0.52, 0.0, 0.0))
    mesh = trimesh.util.concatenate([body, handle])
    parts = np.r_[np.zeros(len(body.faces)), np.ones(len(handle.faces))].astype(np.int32)
    return _nocs_shape(mesh, 0.12, "test-mug", parts, ("body", "handle"), "mug", 6)


def _support(top_z=0.0) -> SupportSurface:
    return SupportSurface(kind="table", size_m=(1.2, 1.0), thickness_m=0.03, color=(0.7, 0.6, 0.5),
                          texture="wood", texture_seed=3, tile_m=0.3, top_z_m=top_z)


def _scene(objects, background=Background("procedural", 5)) -> Scene:
    light = Light(kind="directional", color=(1.0, 1.0, 1.0), intensity=3.0,
                  direction=(0.3, 0.2, -1.0), position=(0.0, 0.0, 1.0))
    objs = [SceneObject(shape, i + 1, pose) for i, (shape, pose) in enumerate(objects)]
    return Scene(objects=objs, support=_support(), lights=[light], ambient=(0.3, 0.3, 0.3),
                 background=background, shadows=True)


def _pose(rotvec=(0, 0, 0), t=(0, 0, 0)):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _upright(shape, xy, yaw=0.0):
    """World pose resting the NOCS (y-up) shape upright on z = 0 at ``xy``."""
    from scipy.spatial.transform import Rotation

    R = (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", 90, degrees=True)).as_matrix()
    z = -(shape.mesh.vertices * shape.scale_m @ R.T)[:, 2].min()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (xy[0], xy[1], z)
    return T


def _cluttered_scene():
    can = shapes.generate("can", 4, "test")
    box = _nocs_shape(trimesh.creation.box((0.08, 0.05, 0.12)), 0.15, "test-box")
    mug = _mug_shape()
    return _scene([
        (can, _upright(can, (0.0, 0.0))),
        (box, _upright(box, (0.07, 0.09), yaw=0.6)),
        (mug, _upright(mug, (-0.08, 0.06), yaw=2.0)),
    ])


def _cast(scene: Scene, cam_to_world, us, vs):
    """Independent ray casting: (id of the first hit (0 table, -1 nothing), z-depth) per pixel."""
    dirs_cam = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], 1)
    R, o = cam_to_world[:3, :3], cam_to_world[:3, 3]
    dirs = dirs_cam @ R.T
    origins = np.tile(o, (len(us), 1))
    best = np.full(len(us), np.inf)  # ray parameter = z-depth since dirs_cam[:, 2] == 1
    ids = np.full(len(us), -1)
    table = trimesh.creation.box((*scene.support.size_m, scene.support.thickness_m))
    table.apply_translation((0, 0, scene.support.top_z_m - scene.support.thickness_m / 2))
    meshes = [(0, table)]
    for obj in scene.objects:
        m = obj.shape.metric_mesh()
        m.apply_transform(obj.pose_world)
        meshes.append((obj.instance_id, m))
    for iid, m in meshes:
        loc, ray, _ = trimesh.ray.ray_triangle.RayMeshIntersector(m).intersects_location(
            origins, dirs, multiple_hits=True)
        dist = ((loc - o) @ R[:, 2])
        for r_, d_ in zip(ray, dist):
            if d_ < best[r_]:
                best[r_], ids[r_] = d_, iid
    return ids, np.where(np.isfinite(best), best, 0.0)


def test_nocs_is_exact_surface_coordinate_of_the_visible_instance(renderer):
    scene = _cluttered_scene()
    cam = camera.look_at((0.05, -0.42, 0.32), (0.0, 0.04, 0.04))
    f = renderer.render(scene, cam)
    assert f.color.shape == (H, W, 3) and f.color.dtype == np.uint8
    assert f.depth_m.dtype == np.float32 and f.instance.dtype == np.int32 and f.nocs.dtype == np.float32
    assert set(np.unique(f.instance)) == {0, 1, 2, 3}

    # Every NOCS pixel is inside its instance's mask; outside masks NOCS is exactly 0.
    assert not np.any(np.any(f.nocs != 0, axis=2) & (f.instance == 0))
    assert np.all(np.abs(f.nocs) <= 0.5)

    for info, obj in zip(f.instances, scene.objects):
        mask = f.instance == info.instance_id
        assert info.pixel_count == mask.sum() > 50
        vs, us = np.nonzero(mask)
        assert info.bbox == (vs.min(), us.min(), vs.max() + 1, us.max() + 1)
        # The pose maps NOCS to the back-projected depth point (p = s R c + t), < 1 mm.
        p = camera.backproject(f.depth_m, K, mask)
        c = f.nocs[mask].astype(np.float64)
        np.testing.assert_array_less(np.linalg.norm(info.scale * c @ info.R.T + info.t - p, axis=1), 1e-3)
        # The camera-frame pose agrees with the world pose and the camera.
        T = camera.invert_rigid(cam) @ obj.pose_world
        np.testing.assert_allclose(info.R, T[:3, :3], atol=1e-12)
        # The NOCS value lies on the instance's NOCS mesh (independent closest-point query).
        sample = c[np.random.default_rng(0).choice(len(c), min(300, len(c)), replace=False)]
        _, dist, _ = trimesh.proximity.closest_point(obj.shape.mesh, sample)
        assert dist.max() * info.scale < 2e-4, (info.instance_id, dist.max())

    # Independent ray casting through every pixel centre: same visible instance, same depth.
    vs, us = np.mgrid[0:H, 0:W]
    us, vs = us.ravel(), vs.ravel()
    ids, depth = _cast(scene, cam, us.astype(float), vs.astype(float))
    rendered = f.instance[vs, us]
    hit = ids >= 0
    assert np.array_equal(hit, f.depth_m[vs, us] > 0)
    mismatch = hit & (np.maximum(ids, 0) != rendered)
    # A pixel centre lying within float rounding of a silhouette may go either way.
    assert mismatch.sum() <= 2, mismatch.sum()
    same = hit & ~mismatch
    np.testing.assert_allclose(f.depth_m[vs, us][same], depth[same], atol=2e-5)


def test_front_object_hides_the_one_behind(renderer):
    box = _nocs_shape(trimesh.creation.box((0.1, 0.1, 0.1)), 0.17, "test-box-a")
    mug = _mug_shape()
    cam = camera.look_at((0.6, 0.02, 0.12), (0.0, 0.0, 0.05))
    back = (box, _upright(box, (-0.1, 0.0), yaw=0.3))
    front = (mug, _upright(mug, (0.15, 0.0), yaw=-1.2))
    both = renderer.render(_scene([back, front]), cam)
    alone_back = renderer.render(_scene([back]), cam)
    alone_front = renderer.render(_scene([(mug, front[1])]), cam)
    m_back, m_front = alone_back.instance == 1, alone_front.instance == 1
    overlap = m_back & m_front
    assert overlap.sum() > 100  # the mug really is in front of the box
    # Where both project, the front one wins; masks compose exactly.
    expected = np.where(m_front, 2, np.where(m_back, 1, 0))
    assert np.array_equal(both.instance, expected)
    # NOCS and depth of the front object are unchanged by the object behind it.
    np.testing.assert_array_equal(both.nocs[m_front], alone_front.nocs[m_front])
    np.testing.assert_array_equal(both.depth_m[m_front], alone_front.depth_m[m_front])
    assert both.info(1).pixel_count == (m_back & ~m_front).sum()


def test_projection_with_K_lands_on_the_drawn_pixel(renderer):
    """A camera-facing quad whose edges project to chosen sub-pixel positions: the mask must be
    exactly the set of pixel centres inside it (a half-pixel convention error moves an edge).
    The quad is a single surface seen from its back (its normal points away from the camera):
    it must still be drawn in the label pass."""
    z0 = 0.5
    u0, u1, v0, v1 = 40.3, 90.7, 30.2, 70.8
    x0, x1 = (np.array([u0, u1]) - K[0, 2]) * z0 / K[0, 0]
    y0, y1 = (np.array([v0, v1]) - K[1, 2]) * z0 / K[1, 1]
    quad = trimesh.Trimesh(vertices=[[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
                           faces=[[0, 1, 2], [0, 2, 3]], process=False)
    lo, hi = quad.bounds
    shape = _nocs_shape(quad, float(np.linalg.norm(hi - lo)), "test-quad")
    centre = (lo + hi) / 2
    cam = camera.look_at((0.0, 0.0, 1.2), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    T_cam_quad = _pose(t=(centre[0], centre[1], z0))
    f = renderer.render(_scene([(shape, cam @ T_cam_quad)]), cam)

    vs, us = np.mgrid[0:H, 0:W]
    expected = (us >= u0) & (us <= u1) & (vs >= v0) & (vs <= v1)
    assert np.array_equal(f.instance == 1, expected)
    # Depth is the quad's plane, NOCS its linear coordinate.
    np.testing.assert_allclose(f.depth_m[expected], z0, atol=1e-5)
    x = (us[expected] - K[0, 2]) * z0 / K[0, 0]
    np.testing.assert_allclose(f.nocs[expected][:, 0], (x - centre[0]) / shape.scale_m, atol=1e-5)
    # A projected corner lands on the pixel the quad covers there; one pixel further out does not.
    corner = camera.project(np.array([[x1, y1, z0]]), K)[0]
    u, v = np.floor(corner).astype(int)
    assert f.instance[v, u] == 1 and f.instance[v, u + 1] == 0 and f.instance[v + 1, u] == 0
    # The table behind the quad is seen at its own depth (camera 1.2 m above z = 0).
    np.testing.assert_allclose(f.depth_m[~expected & (f.depth_m > 0)], 1.2, atol=1e-4)


def test_handle_visibility_follows_the_view(renderer):
    mug = _mug_shape()
    scene = _scene([(mug, _upright(mug, (0.0, 0.0), yaw=0.0))])  # handle toward world +x
    seen = renderer.render(scene, camera.look_at((0.0, -0.5, 0.2), (0.0, 0.0, 0.06)))  # side view
    hidden = renderer.render(scene, camera.look_at((-0.5, 0.0, 0.06), (0.0, 0.0, 0.06)))  # behind
    handle_faces = mug.part_mask("handle")
    assert handle_faces.any()
    assert seen.info(1).handle_visible and seen.info(1).handle_pixels > 20
    assert np.array_equal(seen.part == 1, (seen.instance == 1) & (seen.part == 1))
    assert hidden.info(1).handle_pixels == 0 and not hidden.info(1).handle_visible
    # Handle pixels carry NOCS outside the body's radius (the handle sits at +x).
    body_max_x = mug.mesh.vertices[mug.mesh.faces[~handle_faces]][..., 0].max()
    assert seen.nocs[seen.part == 1][:, 0].min() > body_max_x - 0.01


def test_background_composited_and_frames_reproducible(renderer, tmp_path):
    import cv2

    img = np.random.default_rng(1).integers(0, 255, (90, 200, 3)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "bg.png"), img)
    scene = _cluttered_scene()
    scene.background = Background("image", seed=2, path=str(tmp_path / "bg.png"))
    cam = camera.look_at((0.3, 0.0, 0.9), (0.0, 0.0, 0.0))  # sees beyond the 1.2 x 1.0 table
    a = renderer.render(scene, cam)
    b = renderer.render(scene, cam)
    for name in ("color", "depth_m", "instance", "nocs", "part"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    bg = load_background(scene.background, H, W)
    empty = a.depth_m == 0
    far = cv2.erode(empty.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert far.sum() > 200
    assert np.array_equal(a.color[far], bg[far])
    assert not np.array_equal(a.color[~empty], bg[~empty])


def test_bad_inputs(renderer):
    with pytest.raises(ValueError, match="width"):
        Renderer(0, 10)
    with pytest.raises(ValueError, match="cam_to_world"):
        renderer.render(_cluttered_scene(), np.diag([2.0, 1.0, 1.0, 1.0]))


def test_camera_helpers():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.5], (50, 3))
    uv = camera.project(pts, camera.CAMERA25_K)
    np.testing.assert_allclose(camera.backproject_pixels(uv[:, 0], uv[:, 1], pts[:, 2], camera.CAMERA25_K),
                               pts, atol=1e-12)
    depth = np.zeros((4, 5))
    depth[1, 2] = 2.0
    np.testing.assert_allclose(camera.backproject(depth, camera.CAMERA25_K),
                               [[(2 - 319.5) * 2 / 577.5, (1 - 239.5) * 2 / 577.5, 2.0]])
    T = camera.look_at((1.0, 2.0, 3.0), (0.0, 0.5, 0.0))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1)
    target_cam = camera.invert_rigid(T) @ np.array([0.0, 0.5, 0.0, 1.0])
    np.testing.assert_allclose(camera.project(target_cam[None, :3], camera.CAMERA25_K), [[319.5, 239.5]])
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0  # image down points away from world up
    G = camera.opencv_to_opengl(T)
    np.testing.assert_allclose(G[:3, 2], -T[:3, 2])  # OpenGL looks down -z
    np.testing.assert_allclose(camera.opencv_to_opengl(G), T)
    np.testing.assert_allclose(camera.scale_intrinsics(camera.CAMERA25_K, 0.25)[:2, 2], [79.5, 59.5])
    with pytest.raises(ValueError, match="K"):
        camera.backproject(depth, np.eye(2))


def test_edge_antialiasing_touches_only_label_edges_and_keeps_labels_exact(renderer):
    """antialias="edge": equal to the hard single-sampled colour away from label borders, the
    mean of itself and a 3 x 3 Gaussian on them; the label outputs are those of any mode."""
    import cv2

    from simdata.render import label_edges

    scene = _cluttered_scene()
    cam = camera.look_at((0.05, -0.42, 0.32), (0.0, 0.04, 0.04))
    hard_r = Renderer(W, H, K, antialias="none")
    try:
        soft, hard = renderer.render(scene, cam), hard_r.render(scene, cam)
    finally:
        hard_r.close()
    for name in ("depth_m", "instance", "nocs", "part"):
        assert np.array_equal(getattr(soft, name), getattr(hard, name)), name
    # the label codes, rebuilt from the outputs: instance, part, support vs background
    codes = (soft.instance.astype(np.int64) * 256 + soft.part + 1) * 3 + soft.support_mask + 2 * (soft.depth_m > 0)
    edge = label_edges(codes)
    assert 0 < edge.sum() < 0.2 * edge.size
    assert np.array_equal(soft.color[~edge], hard.color[~edge])
    g = np.array([1.0, 2.0, 1.0]) / 4
    ref = 0.5 * hard.color.astype(np.float64) + 0.5 * cv2.sepFilter2D(
        hard.color.astype(np.float64), -1, g, g, borderType=cv2.BORDER_REFLECT_101)
    assert np.abs(soft.color[edge] - ref[edge]).max() <= 1.0  # uint8 rounding
    assert not np.array_equal(soft.color[edge], hard.color[edge])


def test_colour_does_not_depend_on_where_pyrender_nodes_live_in_memory():
    """Six spot lights at 640 x 480: pyrender binds lights in the iteration order of a set of nodes; with
    id()-hashed nodes that order (and one grey level in a few pixels) followed memory addresses.
    Fresh renderers built after allocations of different sizes must agree to the byte."""
    scene = _cluttered_scene()
    scene.lights = [Light(kind="spot", color=(1.0, 0.9 + 0.05 * k, 0.8), intensity=6.0 + k,
                          direction=tuple(-np.array([np.cos(a), np.sin(a), 1.4])),
                          position=(0.5 * np.cos(a), 0.5 * np.sin(a), 0.7), outer_cone_rad=0.7)
                    for k, a in enumerate(np.linspace(0.3, 6.0, 6))]
    cam = camera.look_at((0.05, -0.42, 0.32), (0.0, 0.04, 0.04))
    colours, keep = [], []
    for k in range(5):
        keep.append([object() for _ in range(53 * k + 1)])  # shift the addresses of new objects
        with Renderer(4 * W, 4 * H, camera.scale_intrinsics(K, 4.0)) as r:
            colours.append(r.render(scene, cam).color)
    for c in colours[1:]:
        assert np.array_equal(c, colours[0])
