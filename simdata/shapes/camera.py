"""Camera: a rounded body with a lens barrel toward +x, a grip, top hump/dials and details.

Canonical frame (docs/CONVENTIONS.md, read off SPD's mean camera): the lens points toward +x, the width
runs along z, y is up. The grip is on the +z side: that is the user's right hand for someone
behind the camera looking along +x (right = forward x up = x x y = +z), as on real cameras.
No symmetry.

Build frame (metres): the body's box is centred on the origin, front face at x = +body_depth/2.

Families (``family`` indexes ``FAMILIES``; it sets the sampling ranges and the styling):
    dslr        - deep grip, pentaprism hump over the lens, a large multi-ring lens, back screen;
    compact     - thin body with small rounding, a short stack of decreasing rings, small grip;
    instant     - boxy, strongly rounded body, a short wide lens, a flash window and viewfinder;
    rangefinder - retro: wide thin body, a top plate hump with the viewfinder, dials, short lens.

Every primitive is convex (rounded boxes as hulls of spheres, cylinders, a hull for the prism) and
they are combined with manifold3d booleans, so the mesh is one closed watertight solid with outward
normals. Parts: ``body``, ``grip``, ``lens`` (the barrel rings), ``glass`` (the recessed front
element), ``top`` (prism hump / top plate / viewfinder), ``button`` (shutter button and dials),
``flash``, ``display`` (the back screen recess). The convex collision pieces are the primitives'
hulls (the recesses are at most a few mm deep, so the hulls cover the solid to within that).
"""
from __future__ import annotations

import colorsys

import manifold3d
import numpy as np

from simdata.shapes import Built
from simdata.shapes._geometry import (
    frustum_between,
    hull_trimesh,
    rounded_box,
    solid_to_trimesh,
    tagged,
    uniform,
)

CATEGORY = "camera"

FAMILIES = ("dslr", "compact", "instant", "rangefinder")
_FAMILY_P = (0.4, 0.15, 0.25, 0.2)

PART_NAMES = ("body", "grip", "lens", "glass", "top", "button", "flash", "display")

# Ranges keep any combination inside the category's diagonal range (0.12-0.34 m): the smallest
# body with the shortest lens has a 0.122 m diagonal, the largest one 0.33 m.
PARAM_RANGES = {
    "family": (0, 3),  # index into FAMILIES (rounded); the name is accepted too
    "body_width": (0.10, 0.19),  # m, along z
    "body_height": (0.06, 0.15),  # m, along y, without the top hump
    "body_depth": (0.025, 0.09),  # m, along x, without grip and lens
    "body_radius": (0.001, 0.03),  # m, edge rounding (capped below half the smallest extent)
    "lens_radius": (0.010, 0.045),  # m, first (rearmost) ring; capped to stay on the front face
    "lens_length": (0.010, 0.11),  # m, from the front face to the lens front
    "lens_rings": (1, 4),  # number of stacked rings (rounded)
    "lens_taper": (0.0, 0.35),  # fraction of the radius lost from the first ring to the last
    "lens_y": (-0.2, 0.2),  # lens axis height, fraction of body height from the centre
    "lens_z": (-0.3, 0.3),  # lens axis across, fraction of body width from the centre
    "glass_radius": (0.5, 0.9),  # front element radius / last ring radius
    "glass_depth": (0.001, 0.012),  # m, how far the front element sits behind the lens front
    "grip_depth": (0.0, 0.035),  # m, protrusion of the grip beyond the front face (0: none)
    "grip_width": (0.10, 0.30),  # fraction of body width
    "prism_height": (0.0, 0.03),  # m, DSLR pentaprism hump above the body (0: none)
    "prism_width": (0.25, 0.5),  # fraction of body width at its base
    "top_bump": (0.0, 0.02),  # m, viewfinder / top-plate hump height (0: none)
    "dial_radius": (0.0, 0.016),  # m, mode dial on the top, -z side (0: none)
    "button_radius": (0.003, 0.007),  # m, shutter button above the grip
    "flash_size": (0.0, 0.04),  # m, width of the flash window on the front, upper corner (0: none)
    "back_screen": (0.0, 0.8),  # fraction of the back face taken by the screen recess (0: none)
}


def sample_params(rng: np.random.Generator) -> dict[str, float]:
    # Centred on REAL275's mean camera (88 x 128 x 156 mm, depth x height x width).
    family = int(rng.choice(len(FAMILIES), p=_FAMILY_P))
    name = FAMILIES[family]
    if name == "dslr":
        w, h, d = uniform(rng, 0.145, 0.178), uniform(rng, 0.102, 0.124), uniform(rng, 0.045, 0.062)
        p = {
            "body_radius": uniform(rng, 0.006, 0.014),
            "lens_radius": uniform(rng, 0.028, 0.038),
            # a real DSLR lens always reaches well beyond the grip
            "lens_length": uniform(rng, 0.042, 0.085),
            "lens_rings": int(rng.integers(2, 5)),
            "lens_taper": uniform(rng, 0.0, 0.12),
            "lens_y": uniform(rng, -0.08, 0.0),
            "grip_depth": uniform(rng, 0.016, 0.028),
            "grip_width": uniform(rng, 0.2, 0.26),
            "prism_height": uniform(rng, 0.018, 0.028),
            "prism_width": uniform(rng, 0.32, 0.42),
            "top_bump": 0.0,
            "dial_radius": uniform(rng, 0.009, 0.014),
            "flash_size": 0.0,
            "back_screen": uniform(rng, 0.5, 0.7),
        }
    elif name == "compact":
        w, h, d = uniform(rng, 0.10, 0.122), uniform(rng, 0.062, 0.075), uniform(rng, 0.028, 0.04)
        p = {
            "body_radius": uniform(rng, 0.004, 0.01),
            "lens_radius": uniform(rng, 0.016, 0.024),
            "lens_length": uniform(rng, 0.012, 0.03),
            "lens_rings": int(rng.integers(2, 5)),
            "lens_taper": uniform(rng, 0.1, 0.3),
            "lens_y": uniform(rng, -0.05, 0.05),
            "grip_depth": float(rng.choice([0.0, uniform(rng, 0.003, 0.008)])),
            "grip_width": uniform(rng, 0.12, 0.2),
            "prism_height": 0.0,
            "prism_width": 0.3,
            "top_bump": float(rng.choice([0.0, uniform(rng, 0.004, 0.01)])),
            "dial_radius": float(rng.choice([0.0, uniform(rng, 0.006, 0.009)])),
            "flash_size": float(rng.choice([0.0, uniform(rng, 0.012, 0.02)])),
            "back_screen": uniform(rng, 0.6, 0.8),
        }
    elif name == "instant":
        w, h, d = uniform(rng, 0.135, 0.175), uniform(rng, 0.115, 0.145), uniform(rng, 0.06, 0.085)
        p = {
            "body_radius": uniform(rng, 0.012, 0.024),
            "lens_radius": uniform(rng, 0.024, 0.036),
            "lens_length": uniform(rng, 0.012, 0.03),
            "lens_rings": int(rng.integers(1, 3)),
            "lens_taper": uniform(rng, 0.0, 0.15),
            "lens_y": uniform(rng, -0.1, 0.05),
            "grip_depth": float(rng.choice([0.0, uniform(rng, 0.004, 0.012)])),
            "grip_width": uniform(rng, 0.15, 0.25),
            "prism_height": 0.0,
            "prism_width": 0.3,
            "top_bump": float(rng.choice([0.0, uniform(rng, 0.004, 0.012)])),
            "dial_radius": 0.0,
            "flash_size": uniform(rng, 0.02, 0.035),
            "back_screen": 0.0,
        }
    else:  # rangefinder / retro
        w, h, d = uniform(rng, 0.135, 0.16), uniform(rng, 0.08, 0.095), uniform(rng, 0.035, 0.048)
        p = {
            "body_radius": uniform(rng, 0.003, 0.008),
            "lens_radius": uniform(rng, 0.02, 0.028),
            "lens_length": uniform(rng, 0.02, 0.05),
            "lens_rings": int(rng.integers(2, 5)),
            "lens_taper": uniform(rng, 0.0, 0.15),
            "lens_y": uniform(rng, -0.08, 0.0),
            "grip_depth": float(rng.choice([0.0, uniform(rng, 0.003, 0.01)])),
            "grip_width": uniform(rng, 0.12, 0.2),
            "prism_height": 0.0,
            "prism_width": 0.3,
            "top_bump": uniform(rng, 0.008, 0.016),
            "dial_radius": uniform(rng, 0.008, 0.013),
            "flash_size": 0.0,
            "back_screen": uniform(rng, 0.5, 0.7),
        }
    # the lens sits between the -z edge and the grip; DSLR lenses are centred under the prism
    lens_z = uniform(rng, -0.16, -0.04) if name in ("dslr", "rangefinder") else uniform(rng, -0.22, 0.0)
    p.update(
        {
            "family": family,
            "body_width": w,
            "body_height": h,
            "body_depth": d,
            "lens_z": lens_z,
            "glass_radius": uniform(rng, 0.6, 0.85),
            "glass_depth": uniform(rng, 0.002, min(0.01, 0.5 * p["lens_length"])),
            "button_radius": uniform(rng, 0.0035, 0.006),
        }
    )
    return {k: (float(v) if not isinstance(v, (int, np.integer)) else int(v)) for k, v in p.items()}


def _family(value) -> str:
    if isinstance(value, str):
        if value not in FAMILIES:
            raise ValueError(f"camera: parameter family={value!r}: expected one of {FAMILIES}")
        return value
    return FAMILIES[int(np.clip(round(float(value)), 0, len(FAMILIES) - 1))]


def _hsv(h, s, v) -> np.ndarray:
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return np.array([r * 255, g * 255, b * 255, 255], dtype=np.uint8)


def _colors(family: str, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, float]]:
    """(len(PART_NAMES), 4) RGBA colours and the material for a family."""
    black = _hsv(0.0, 0.0, rng.uniform(0.06, 0.16))
    if family == "instant":
        body = _hsv(rng.uniform(0, 1), rng.uniform(0.15, 0.55), rng.uniform(0.7, 0.95))
        lens, top = _hsv(0, 0, rng.uniform(0.8, 0.95)), body
        material = {"metallic": 0.0, "roughness": uniform(rng, 0.4, 0.7)}
    elif family == "rangefinder":
        silver = _hsv(0.0, 0.0, rng.uniform(0.65, 0.82))
        body = black if rng.random() < 0.6 else _hsv(rng.uniform(0.05, 0.1), rng.uniform(0.3, 0.6), 0.35)
        top = silver if rng.random() < 0.7 else black
        lens = silver if rng.random() < 0.5 else black
        material = {"metallic": uniform(rng, 0.3, 0.7), "roughness": uniform(rng, 0.3, 0.5)}
    elif family == "compact":
        body = black if rng.random() < 0.5 else _hsv(0.0, 0.0, rng.uniform(0.55, 0.85))
        lens, top = _hsv(0.0, 0.0, rng.uniform(0.2, 0.6)), body
        material = {"metallic": uniform(rng, 0.2, 0.7), "roughness": uniform(rng, 0.3, 0.5)}
    else:
        body, lens, top = black, _hsv(0.0, 0.0, rng.uniform(0.08, 0.2)), black
        material = {"metallic": uniform(rng, 0.0, 0.2), "roughness": uniform(rng, 0.5, 0.8)}
    grip = _hsv(0.0, 0.0, rng.uniform(0.05, 0.12)) if family != "instant" else body
    glass = _hsv(rng.uniform(0.55, 0.75), rng.uniform(0.3, 0.7), rng.uniform(0.05, 0.15))
    button = _hsv(0.0, 0.0, rng.uniform(0.5, 0.8))
    flash = _hsv(0.12, 0.05, rng.uniform(0.85, 0.95))
    display = _hsv(0.6, 0.3, rng.uniform(0.03, 0.07))
    return np.stack([body, grip, lens, glass, top, button, flash, display]), material


def build(p: dict, rng: np.random.Generator) -> Built:
    """Build one camera from ``p`` (see ``PARAM_RANGES``; metres) in the build frame."""
    family = _family(p["family"])
    w, h, d = p["body_width"], p["body_height"], p["body_depth"]
    r_body = min(p["body_radius"], 0.45 * min(w, h, d))
    solids: list[manifold3d.Manifold] = []  # the positive primitives (unioned)
    part_of_id: dict[int, int] = {}
    pieces = []

    def add(solid, part: str):
        solid, sid = tagged(solid)
        part_of_id[sid] = PART_NAMES.index(part)
        solids.append(solid)
        pieces.append(hull_trimesh(solid))

    add(rounded_box([d, h, w], r_body), "body")
    front = d / 2

    # grip: a rounded block on the +z end of the front, reaching a little behind the front face
    if p["grip_depth"] > 0:
        gw = p["grip_width"] * w
        gd = p["grip_depth"] + 0.5 * d
        gh = 0.92 * h
        grip = rounded_box([gd, gh, gw], min(0.45 * gw, 0.45 * gd, 0.012 + 0.3 * p["grip_depth"]))
        add(grip.translate([front + p["grip_depth"] - gd / 2, -0.04 * h, w / 2 - gw / 2]), "grip")

    # lens: stacked rings of decreasing radius from inside the front face forward along +x
    ly, lz = p["lens_y"] * h, p["lens_z"] * w
    # the first ring must stay on the front face's flat part (inside the rounded edges)
    r0 = min(p["lens_radius"], h / 2 - r_body * 0.3 - abs(ly), w / 2 - abs(lz) - r_body * 0.3)
    if r0 < 0.005:
        raise ValueError(f"camera: lens_y/lens_z/body sizes leave no room for the lens (radius {r0:.4f} m)")
    rings = int(np.clip(round(float(p["lens_rings"])), 1, 4))
    length = p["lens_length"]
    fractions = np.concatenate([[0.0], np.sort(rng.uniform(0.2, 0.9, rings - 1)), [1.0]])
    cuts = front - 0.003 + (length + 0.003) * fractions  # ring boundaries along x
    radii = r0 * (1.0 - p["lens_taper"] * np.arange(rings) / max(rings - 1, 1))
    lens_solids = []
    for k in range(rings):
        seg = frustum_between([cuts[k], ly, lz], [cuts[k + 1], ly, lz], radii[k], segments=48)
        lens_solids.append(seg)
        if k < rings - 1 and cuts[k + 1] - cuts[k] > 0.008:
            # a knurled-looking ridge (focus/zoom ring) in the middle of the longer rings
            mid = 0.5 * (cuts[k] + cuts[k + 1])
            half = 0.25 * (cuts[k + 1] - cuts[k])
            ridge = frustum_between([mid - half, ly, lz], [mid + half, ly, lz], radii[k] * 1.04, segments=48)
            lens_solids.append(ridge)
    lens = manifold3d.Manifold.batch_boolean(lens_solids, manifold3d.OpType.Add)
    add(lens, "lens")

    # top: DSLR prism hump over the lens, or a top-plate / viewfinder bump
    top_y = h / 2
    if p["prism_height"] > 0:
        pw = p["prism_width"] * w
        ph = p["prism_height"]
        base_y = top_y - r_body - 0.002  # start inside the body under its rounded top edge
        bottom = [(x, base_y, z) for x in (-0.42 * d, 0.38 * d) for z in (lz - pw / 2, lz + pw / 2)]
        upper = [(x, top_y + ph, z) for x in (-0.3 * d, 0.12 * d) for z in (lz - 0.3 * pw, lz + 0.3 * pw)]
        add(manifold3d.Manifold.hull_points(np.array(bottom + upper)), "top")
        # hot shoe on the prism's top
        shoe = manifold3d.Manifold.cube([0.018, 0.004, 0.016], center=True)
        add(shoe.translate([-0.1 * d, top_y + ph + 0.0015, lz]), "top")
    if p["top_bump"] > 0:
        tb = p["top_bump"]
        if family == "rangefinder":  # a top plate over most of the width, viewfinder end at -z
            bw, bz = 0.7 * w, -0.15 * w
        else:
            bw, bz = 0.3 * w, lz
        bd = 0.8 * d
        bump = rounded_box([bd, tb + r_body + 0.002, bw], min(0.4 * tb + 0.001, 0.45 * bd))
        add(bump.translate([0.0, top_y + (tb - r_body - 0.002) / 2, bz]), "top")
    # shutter button above the grip side, dial on the other end
    bz = w / 2 - max(p["grip_width"], 0.12) * w / 2
    by0 = top_y - r_body - 0.001
    button = frustum_between([0.15 * d, by0, bz], [0.15 * d, top_y + 0.004, bz], p["button_radius"], segments=24)
    add(button, "button")
    if p["dial_radius"] > 0:
        dz = -w / 2 + p["dial_radius"] + max(r_body, 0.006)
        dial = frustum_between([-0.1 * d, by0, dz], [-0.1 * d, top_y + 0.007, dz], p["dial_radius"], segments=32)
        add(dial, "button")
    # flash window on the front, at the upper corner away from the grip (where it does not meet the lens)
    if p["flash_size"] > 0:
        fw = p["flash_size"]
        fh = 0.45 * fw
        fz = -w / 2 + fw / 2 + r_body + 0.004
        fy = h / 2 - fh / 2 - r_body - 0.003
        if abs(fz - lz) < fw / 2 + r0 + 0.002 and abs(fy - ly) < fh / 2 + r0 + 0.002:
            fz = w / 2 - fw / 2 - r_body - 0.004 - (p["grip_width"] * w if p["grip_depth"] > 0 else 0.0)
        flash = manifold3d.Manifold.cube([0.006, fh, fw], center=True)
        add(flash.translate([front - 0.001, fy, fz]), "flash")

    solid = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)

    # recesses: the front element inside the last lens ring, the screen on the back
    g_r = p["glass_radius"] * radii[-1]
    g_depth = min(p["glass_depth"], 0.8 * (cuts[-1] - front))
    lens_front = cuts[-1]
    glass_tool = frustum_between([lens_front - g_depth, ly, lz], [lens_front + 0.002, ly, lz], g_r,
                                segments=48)
    glass_tool, gid = tagged(glass_tool)
    part_of_id[gid] = PART_NAMES.index("glass")
    solid = solid - glass_tool
    if p["back_screen"] > 0:
        sw = min(p["back_screen"] * w, w - 2 * r_body - 0.006)
        sh = min(p["back_screen"] * h, h - 2 * r_body - 0.006)
        if sw > 0.01 and sh > 0.01:
            sz = -w / 2 + r_body + 0.003 + sw / 2  # screen toward the -z side, buttons by the grip
            tool = manifold3d.Manifold.cube([0.0016, sh, sw], center=True).translate([-d / 2, -0.05 * h, sz])
            tool, sid = tagged(tool)
            part_of_id[sid] = PART_NAMES.index("display")
            solid = solid - tool

    colors, material = _colors(family, rng)
    mesh, face_parts = solid_to_trimesh(solid, part_of_id, colors, default_part=0)
    # the glass tool also cut the recess wall: that is the inside of the barrel, not the glass
    wall = (face_parts == PART_NAMES.index("glass")) & (mesh.face_normals[:, 0] < 0.9)
    face_parts[wall] = PART_NAMES.index("lens")
    mesh.visual.face_colors[wall] = colors[PART_NAMES.index("lens")]
    return Built(
        mesh=mesh,
        face_parts=face_parts,
        part_names=PART_NAMES,
        material=material,
        convex_pieces=pieces,
    )
