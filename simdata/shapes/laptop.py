"""Laptop: a base slab and a screen slab joined at a hinge barrel, opened 70°–135°.

Canonical frame (docs/CONVENTIONS.md, read off SPD's mean laptop): left-right along z, the mirror
plane is xy (the laptop is invariant under z -> -z), the hinge lies on the -x side, the base extends
from it toward +x at the bottom (along -y), and the screen rises from the hinge with its display
facing +x.

Build frame (metres): the base's back edge at x = 0, its bottom at y = 0, centred on z = 0. The
hinge axis runs along z through C = (r_hinge, t_base); the screen's mid-plane passes through C in
the direction u = (cos a, sin a, 0), a = opening angle between base and screen, so the display
normal is n = (sin a, -cos a, 0) (= +x for a = 90°).

Geometry: base (plan-rounded, optionally wedge-tapered toward the front), screen lid, hinge barrel,
each convex; the display is a shallow recess in the lid's front face, the keyboard an optional
recess (optionally with keys in slight relief) and the touchpad a shallow recess in the base top.
Everything is one boolean union / difference (manifold3d), so the mesh is a single closed,
watertight solid with outward normals. Parts: ``base``, ``screen`` (the lid), ``display`` (the
recess floor), ``hinge``, ``keyboard`` (the recess), ``keys``, ``touchpad``. The convex collision
pieces are the base, lid and barrel hulls (the recesses are < 2 mm deep, so the hulls cover the
solid to within that). A grasp planner finds the lid's top edge as the highest ``screen`` vertices
and the base's front edge as the largest-x ``base`` vertices.
"""
from __future__ import annotations

import colorsys

import manifold3d
import numpy as np

from simdata.shapes import Built
from simdata.shapes._geometry import (
    frustum_between,
    hull_trimesh,
    rounded_rect_prism,
    solid_to_trimesh,
    tagged,
)

CATEGORY = "laptop"

KEYBOARD_STYLES = ("none", "recess", "keys")

PARAM_RANGES = {
    "width": (0.26, 0.42),  # m, along z (left-right)
    "depth": (0.16, 0.30),  # m, base front-to-back (x)
    "screen_height": (0.15, 0.30),  # m, lid length from the hinge axis to its top edge
    "base_thickness": (0.008, 0.030),  # m, at the hinge
    "front_taper": (0.0, 0.5),  # fraction of the base thickness lost at the front edge (wedge)
    "screen_thickness": (0.004, 0.012),  # m
    "opening_deg": (70.0, 135.0),  # angle between base and screen
    "corner_radius": (0.0, 0.02),  # m, plan-view rounding of base and lid corners
    "side_bezel": (0.003, 0.025),  # m, display inset from the lid's left/right edges
    "top_bezel": (0.003, 0.030),  # m, display inset from the lid's top edge
    "chin": (0.012, 0.050),  # m, display inset from the hinge axis (bottom bezel)
    "display_inset": (0.0003, 0.002),  # m, depth of the display recess
    "hinge_width": (0.4, 0.96),  # fraction of the width covered by the hinge barrel
    "hinge_scale": (1.1, 1.6),  # barrel radius / half the screen thickness
    "keyboard": (0, 2),  # index into KEYBOARD_STYLES (none, recess, keys); the name is accepted too
    "keyboard_depth": (0.0004, 0.002),  # m, keyboard recess depth
    "touchpad_depth": (0.0, 0.001),  # m, touchpad recess depth (0: none)
}

#: Body colour families: (name, probability); see _body_color.
_FINISHES = (("silver", 0.35), ("space_grey", 0.25), ("black", 0.3), ("white", 0.04), ("tinted", 0.06))


def sample_params(rng: np.random.Generator) -> dict[str, float | str]:
    # Centred on REAL275's mean laptop (346 x 200 x 335 mm): a ~13-15" machine opened ~118°.
    width = float(np.clip(rng.normal(0.336, 0.028), 0.27, 0.40))
    depth = width * rng.uniform(0.66, 0.75)
    return {
        "width": width,
        "depth": float(depth),
        "screen_height": float(depth * rng.uniform(0.85, 0.95)),
        "base_thickness": float(rng.uniform(0.010, 0.022)),
        "front_taper": float(rng.choice([0.0, rng.uniform(0.1, 0.45)], p=[0.5, 0.5])),
        "screen_thickness": float(rng.uniform(0.005, 0.0095)),
        "opening_deg": float(np.clip(rng.normal(119.0, 10.0), 80.0, 135.0)),
        "corner_radius": float(rng.choice([0.0, rng.uniform(0.004, 0.016)], p=[0.2, 0.8])),
        "side_bezel": float(rng.uniform(0.004, 0.02)),
        "top_bezel": float(rng.uniform(0.005, 0.022)),
        "chin": float(rng.uniform(0.015, 0.04)),
        "display_inset": float(rng.uniform(0.0005, 0.0015)),
        "hinge_width": float(rng.uniform(0.5, 0.9)),
        "hinge_scale": float(rng.uniform(1.15, 1.5)),
        "keyboard": int(rng.choice(len(KEYBOARD_STYLES), p=[0.15, 0.35, 0.5])),
        "keyboard_depth": float(rng.uniform(0.0006, 0.0015)),
        "touchpad_depth": float(rng.choice([0.0, rng.uniform(0.0003, 0.0008)], p=[0.3, 0.7])),
    }


def _frame(cols: np.ndarray, origin) -> np.ndarray:
    """(3, 4) affine from rotation columns (3, 3) and an origin (3,)."""
    return np.column_stack([cols, np.asarray(origin, dtype=np.float64)])


#: Rotation taking a rounded_rect_prism (plan in xy, thickness along z) to lie flat: its y -> z, z -> y.
_FLAT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _base_solid(p) -> manifold3d.Manifold:
    """The base slab, x in [0, depth], bottom at y = 0; top face tapering linearly toward the front."""
    d, w, t = p["depth"], p["width"], p["base_thickness"]
    slab = rounded_rect_prism(d, w, t, p["corner_radius"]).transform(_frame(_FLAT, [d / 2, t / 2, 0.0]))
    verts = np.asarray(slab.to_mesh64().vert_properties)[:, :3].copy()
    # y -> y * f(x) with f linear: the box becomes a wedge (still convex), thinner at the front.
    verts[:, 1] *= 1.0 - p["front_taper"] * np.clip(verts[:, 0] / d, 0.0, 1.0)
    return manifold3d.Manifold.hull_points(verts)


def _top_of_base(p, x):
    """Height of the base's top face at x (m)."""
    return p["base_thickness"] * (1.0 - p["front_taper"] * x / p["depth"])


def _on_base_top(p, x0, x1, half_w, below, above, z0=0.0) -> manifold3d.Manifold:
    """A box over x in [x0, x1], z in z0 ± half_w, from ``below`` under the base's (sloped) top face
    to ``above`` over it, tilted with the face; metres.
    """
    ang = np.arctan(-p["base_thickness"] * p["front_taper"] / p["depth"])
    c, s = np.cos(ang), np.sin(ang)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    box = manifold3d.Manifold.cube([(x1 - x0) / c, below + above, 2 * half_w], center=True)
    xm = 0.5 * (x0 + x1)
    on_surface = np.array([xm, _top_of_base(p, xm), z0])
    return box.transform(_frame(rot, on_surface + rot[:, 1] * (above - below) / 2))


def _keys(p, x0, x1, half_w, rng) -> list[manifold3d.Manifold]:
    """Key caps standing in the keyboard recess, tops 0.1 mm under the base top (slight relief).

    Each cap reaches 0.2 mm into the recess floor so the union overlaps instead of touching.
    """
    rows = int(rng.integers(5, 7))
    cols = int(rng.integers(13, 16))
    pitch_x, pitch_z = (x1 - x0) / rows, 2 * half_w / cols
    gap = min(pitch_x, pitch_z) * rng.uniform(0.12, 0.22)
    below, above = p["keyboard_depth"] + 0.0002, -0.0001
    caps = []
    for i in range(rows):
        xa, xb = x0 + i * pitch_x + gap / 2, x0 + (i + 1) * pitch_x - gap / 2
        edges = -half_w + pitch_z * np.arange(cols + 1)
        spans = list(zip(edges[:-1] + gap / 2, edges[1:] - gap / 2))
        if i == rows - 1:  # the front row: a space bar between four keys each side
            spans = spans[:4] + [(spans[4][0], spans[-5][1])] + spans[-4:]
        for za, zb in spans:
            caps.append(_on_base_top(p, xa, xb, (zb - za) / 2, below, above, z0=(za + zb) / 2))
    return caps


def _keyboard_style(value) -> str:
    """KEYBOARD_STYLES name from an index (rounded; as PARAM_RANGES allows) or a name."""
    if isinstance(value, str):
        if value not in KEYBOARD_STYLES:
            raise ValueError(f"laptop: parameter keyboard={value!r}: expected one of {KEYBOARD_STYLES}")
        return value
    return KEYBOARD_STYLES[int(np.clip(round(float(value)), 0, len(KEYBOARD_STYLES) - 1))]


def _body_color(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """(RGBA uint8, metallic) of the case."""
    names = [n for n, _ in _FINISHES]
    finish = rng.choice(names, p=[q for _, q in _FINISHES])
    if finish == "silver":
        v, s, h, metal = rng.uniform(0.72, 0.86), rng.uniform(0.0, 0.04), rng.uniform(0.5, 0.65), 0.7
    elif finish == "space_grey":
        v, s, h, metal = rng.uniform(0.35, 0.5), rng.uniform(0.0, 0.05), rng.uniform(0.5, 0.65), 0.6
    elif finish == "black":
        v, s, h, metal = rng.uniform(0.08, 0.18), rng.uniform(0.0, 0.06), rng.uniform(0.0, 1.0), 0.1
    elif finish == "white":
        v, s, h, metal = rng.uniform(0.88, 0.95), rng.uniform(0.0, 0.03), rng.uniform(0.0, 1.0), 0.05
    else:
        v, s, h, metal = rng.uniform(0.5, 0.8), rng.uniform(0.15, 0.45), rng.uniform(0.0, 1.0), 0.6
    return _hsv_rgba(h, s, v), float(metal)


def _hsv_rgba(h: float, s: float, v: float) -> np.ndarray:
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return np.array([r * 255, g * 255, b * 255, 255], dtype=np.uint8)


def _shade(rgba: np.ndarray, factor: float) -> np.ndarray:
    out = rgba.astype(np.float64)
    out[:3] = np.clip(out[:3] * factor, 0, 255)
    return out.astype(np.uint8)


def build(p: dict, rng: np.random.Generator) -> Built:
    """Build one laptop from ``p`` (see ``PARAM_RANGES``; metres, degrees) in the build frame."""
    keyboard = _keyboard_style(p["keyboard"])
    w, d = p["width"], p["depth"]
    t_b, t_s, h_s = p["base_thickness"], p["screen_thickness"], p["screen_height"]
    a = np.deg2rad(p["opening_deg"])
    u = np.array([np.cos(a), np.sin(a), 0.0])
    n = np.array([np.sin(a), -np.cos(a), 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    # The barrel contains the lid's bottom end (+2 % for the polygonal circle) and stays inside the
    # base's height, so the union is one solid however the lid is opened.
    r_h = float(np.clip(p["hinge_scale"] * t_s / 2, 0.51 * t_s * 1.02, 0.95 * t_b))
    hinge_axis = np.array([r_h, t_b, 0.0])

    base, id_base = tagged(_base_solid(p))
    # The lid reaches `ext` below the hinge axis so that, beside the barrel, it overlaps the base
    # (at 90° its end face would otherwise lie exactly on the base's top face).
    ext = min(0.5 * t_s, 0.3 * t_b)
    lid_plan = rounded_rect_prism(h_s + ext, w, t_s, p["corner_radius"])
    lid_plan = lid_plan.transform(_frame(np.column_stack([u, ez, n]), hinge_axis + u * (h_s - ext) / 2))
    screen, id_screen = tagged(lid_plan)
    hw = p["hinge_width"] * w / 2
    barrel, id_hinge = tagged(frustum_between(hinge_axis - ez * hw, hinge_axis + ez * hw, r_h, segments=32))

    solid = manifold3d.Manifold.batch_boolean([base, screen, barrel], manifold3d.OpType.Add)

    # display: a recess in the lid's front face (the n side), bezels all round
    disp_len = h_s - p["chin"] - p["top_bezel"]
    disp_w = w - 2 * p["side_bezel"]
    if disp_len <= 0.02 or disp_w <= 0.02:
        bezels = (p["chin"], p["top_bezel"], p["side_bezel"])
        raise ValueError(f"laptop: bezels (chin, top, side) = {bezels} leave no display")
    inset = p["display_inset"]
    disp_tool = manifold3d.Manifold.cube([disp_len, disp_w, 2 * inset], center=True)
    disp_centre = hinge_axis + u * (p["chin"] + disp_len / 2) + n * (t_s / 2)
    disp_tool, id_display = tagged(disp_tool.transform(_frame(np.column_stack([u, ez, n]), disp_centre)))
    solid = solid - disp_tool

    part_names = ["base", "screen", "display", "hinge", "keyboard", "keys", "touchpad"]
    part_of_id = {id_base: 0, id_screen: 1, id_display: 2, id_hinge: 3}

    # keyboard area: behind a touchpad, in front of a speaker/hinge margin
    margin_back = 2 * r_h + rng.uniform(0.008, 0.02)
    kb_x0 = margin_back
    kb_x1 = kb_x0 + d * rng.uniform(0.40, 0.48)
    kb_half_w = w / 2 * rng.uniform(0.82, 0.92)
    if keyboard != "none":
        tool, id_kb = tagged(_on_base_top(p, kb_x0, kb_x1, kb_half_w, p["keyboard_depth"], 0.001))
        part_of_id[id_kb] = 4
        solid = solid - tool
        if keyboard == "keys":
            caps = _keys(p, kb_x0 + 0.002, kb_x1 - 0.002, kb_half_w - 0.002, rng)
            caps, id_keys = tagged(manifold3d.Manifold.batch_boolean(caps, manifold3d.OpType.Add))
            part_of_id[id_keys] = 5
            solid = solid + caps
    if p["touchpad_depth"] > 0:
        tp_x0 = kb_x1 + rng.uniform(0.008, 0.015)
        tp_x1 = min(tp_x0 + d * rng.uniform(0.25, 0.35), d - 0.012)
        if tp_x1 > tp_x0 + 0.02:
            tp_half = w * rng.uniform(0.15, 0.25)
            tool, id_tp = tagged(_on_base_top(p, tp_x0, tp_x1, tp_half, p["touchpad_depth"], 0.001))
            part_of_id[id_tp] = 6
            solid = solid - tool

    body, metallic = _body_color(rng)
    dark = rng.random() < 0.5 or body[:3].mean() < 80
    kb_color = np.array([28, 28, 30, 255], np.uint8) if dark else _shade(body, 0.9)
    colors = np.stack(
        [
            body,
            _shade(body, rng.uniform(0.92, 1.0)),  # lid, sometimes a touch darker/anodised
            _hsv_rgba(rng.uniform(0.55, 0.68), rng.uniform(0.1, 0.5), rng.uniform(0.03, 0.09)),  # display
            _shade(body, 0.7),  # hinge
            kb_color,
            _shade(kb_color, 1.6) if dark else _shade(body, 1.05),  # key caps
            _shade(body, 0.95),  # touchpad
        ]
    )
    mesh, face_parts = solid_to_trimesh(solid, part_of_id, colors, default_part=0)
    # the display tool also cut the recess's rim walls: those belong to the lid
    rim = (face_parts == 2) & (mesh.face_normals @ n < 0.9)
    face_parts[rim] = 1
    mesh.visual.face_colors[rim] = colors[1]
    pieces = [hull_trimesh(base), hull_trimesh(screen), hull_trimesh(barrel)]
    return Built(
        mesh=mesh,
        face_parts=face_parts,
        part_names=tuple(part_names),
        material={"metallic": metallic, "roughness": float(rng.uniform(0.3, 0.6))},
        convex_pieces=pieces,
    )
