"""Bowl: a revolved, closed wall profile with a foot ring, a rounded lip and a hollow interior.

The outer wall is a superellipse quadrant from the foot (horizontal tangent) up to the rim, sheared
outward by ``flare`` so the rim can open up like a salad or noodle bowl; ``wall_exponent`` runs from
nearly conical (1.3) through elliptic (2) to a boxy, near-vertical cereal/ramen wall (3.5). The inner
wall is the same curve with semi-axes reduced by the wall thickness, so the profile can never fold
over itself. Closed profile (axis at the underside -> foot ring -> outer wall -> lip -> inner wall ->
inner floor -> axis), hence watertight. Families: ``cereal``, ``soup`` (deep), ``salad`` (wide and
shallow), ``rice`` (small). Rotationally symmetric about y. Parts: ``bowl`` and ``rim`` (the lip bead).

Collision pieces (:func:`convex_pieces`) come from the profile in tens of milliseconds: the floor
and foot, and the wall in profile bands times angular sectors (about 44 hulls) that take 1-4.5 %
of the cavity, where V-HACD took 1.5-2.5 s and filled 14-30 % of it.
"""
from __future__ import annotations

import numpy as np
import trimesh

from simdata import categories
from simdata.shapes import Built
from simdata.shapes._geometry import (
    arc_points,
    paint_faces,
    random_color,
    revolve_y,
    revolved_cup_pieces,
    uniform,
)

CATEGORY = "bowl"
FAMILIES = ("cereal", "soup", "salad", "rice")

PARAM_RANGES = {
    "family": (0, 0),  # one of FAMILIES (a string; check_params skips strings)
    "radius": (0.045, 0.135),  # m, outer rim radius (where the wall meets the lip)
    "height": (0.03, 0.115),  # m, foot bottom to lip top
    "wall_thickness": (0.002, 0.009),  # m
    "wall_exponent": (1.3, 3.5),  # superellipse exponent of the wall curve
    "flare": (0.0, 0.6),  # outward shear of the wall (dr/dy at the rim)
    "foot_radius": (0.3, 0.65),  # foot ring outer radius, fraction of ``radius``
    "foot_height": (0.002, 0.012),  # m
    "foot_width": (0.002, 0.01),  # m
    "lip_factor": (1.0, 1.8),  # lip bead radius / half the horizontal wall thickness: 1 = plain rounded lip
}

_SECTIONS = 64
_MAX_PIECES = 44  # convex collision pieces: the cavity layer shrinks about as 1 / count
_INSET_M = 0.0009  # inner-wall tolerance of the pieces (< 1 mm, the coverage tolerance)


def sample_params(rng: np.random.Generator) -> dict:
    """Draw a family, then its dimensions (metres)."""
    family = str(rng.choice(FAMILIES, p=[0.35, 0.3, 0.2, 0.15]))
    if family == "cereal":
        radius, height = uniform(rng, 0.065, 0.088), uniform(rng, 0.06, 0.09)
        exponent, flare = uniform(rng, 1.8, 3.0), uniform(rng, 0.0, 0.3)
    elif family == "soup":
        radius, height = uniform(rng, 0.078, 0.1), uniform(rng, 0.078, 0.108)
        exponent, flare = uniform(rng, 2.0, 3.4), uniform(rng, 0.0, 0.25)
    elif family == "salad":
        radius, height = uniform(rng, 0.088, 0.125), uniform(rng, 0.05, 0.075)
        exponent, flare = uniform(rng, 1.4, 2.2), uniform(rng, 0.1, 0.5)
    else:  # rice
        radius, height = uniform(rng, 0.05, 0.065), uniform(rng, 0.04, 0.06)
        exponent, flare = uniform(rng, 1.8, 2.8), uniform(rng, 0.0, 0.3)
    thickness = uniform(rng, 0.0025, 0.006)
    foot = uniform(rng, 0.35, 0.55)
    # The shear eats into the wall's radial run: keep at least 40 % of it as curved wall, and
    # enough for the inner wall (which is a wall thickness further in).
    run = radius * (1.0 - foot)
    flare = max(0.0, min(flare, 0.6 * run / height, (run - 5.0 * thickness) / height))
    return {
        "family": family,
        "radius": radius,
        "height": height,
        "wall_thickness": thickness,
        "wall_exponent": exponent,
        "flare": flare,
        "foot_radius": foot,
        "foot_height": uniform(rng, 0.003, 0.009),
        "foot_width": uniform(rng, 0.003, 0.007),
        "lip_factor": uniform(rng, 1.0, 1.5),
    }


def _wall(r0: float, y0: float, a: float, b: float, n: float, flare: float, m: int) -> np.ndarray:
    """(m, 2) superellipse quadrant from (r0, y0) (horizontal tangent) to (r0 + a, y0 + b), sheared."""
    theta = np.linspace(0.0, 0.5 * np.pi, m)
    r = r0 + a * np.sin(theta) ** (2.0 / n)
    y = y0 + b * (1.0 - np.cos(theta) ** (2.0 / n))
    return np.stack([r + flare * (y - y0), y], axis=1)


def _dims(p: dict) -> dict[str, float]:
    """Derived profile dimensions (m), checked for consistency."""
    t, flare = p["wall_thickness"], p["flare"]
    t_h = t * np.sqrt(1.0 + flare**2)  # horizontal thickness of a wall sheared by ``flare``
    rb = 0.5 * t_h * p["lip_factor"]  # lip bead radius
    half = 0.5 * t_h
    join = np.sqrt(max(rb**2 - half**2, 0.0))  # depth below the bead centre where the walls join it
    rim_y = p["height"] - rb  # bead centre height
    wall_top = rim_y - join
    fh = p["foot_height"]
    r0 = p["foot_radius"] * p["radius"]
    b_out = wall_top - fh
    a_out = p["radius"] - r0 - flare * b_out
    b_in = b_out - t
    a_in = a_out - t_h + flare * t  # inner rim radius = radius - t_h
    d = dict(rb=rb, join=join, rim_y=rim_y, wall_top=wall_top, fh=fh, r0=r0)
    d.update(a_out=a_out, b_out=b_out, a_in=a_in, b_in=b_in, t_h=t_h)
    if p["family"] not in FAMILIES:
        raise ValueError(f"bowl: family must be one of {FAMILIES}, got {p['family']!r}")
    if b_in < 2 * t or a_in < 2 * t:
        raise ValueError(
            "bowl: radius/height too small for wall_thickness, foot_radius, foot_height and flare "
            f"(inner semi-axes {a_in:.4f} x {b_in:.4f} m)"
        )
    if p["foot_width"] > 0.8 * r0:
        raise ValueError("bowl: foot_width must be below 0.8 * foot_radius * radius")
    return d


def profile_parts(p: dict) -> dict[str, np.ndarray]:
    """The profile's pieces, (K, 2) (radius, height) metres each: ``foot`` (the axis point under the
    floor -> foot ring), ``outer`` (outer wall, foot up to the lip), ``lip`` (the bead,
    strictly between the walls), ``inner`` (inner wall, floor up to the lip) and ``floor`` (the
    inner floor's axis point). :func:`profile` joins them."""
    d = _dims(p)
    t, fh, fw, r0 = p["wall_thickness"], d["fh"], p["foot_width"], d["r0"]
    bevel = 0.3 * min(fw, fh)
    foot = np.array([[0.0, fh], [r0 - fw, fh], [r0 - fw + bevel, 0.0], [r0 - bevel, 0.0]])
    outer = _wall(r0, fh, d["a_out"], d["b_out"], p["wall_exponent"], p["flare"], 40)
    # Lip: a circular bead centred in the wall's thickness, joined to both walls.
    centre = (p["radius"] - 0.5 * d["t_h"], d["rim_y"])
    ang = np.arctan2(d["join"], 0.5 * d["t_h"])
    lip = arc_points(centre, d["rb"], -ang, np.pi + ang, 13)[1:-1]
    inner = _wall(r0, fh + t, d["a_in"], d["b_in"], p["wall_exponent"], p["flare"], 40)
    return {"foot": foot, "outer": outer, "lip": lip, "inner": inner, "floor": np.array([[0.0, fh + t]])}


def profile(p: dict) -> np.ndarray:
    """(N, 2) closed (radius, height) outline in metres, axis -> foot -> outer wall -> lip -> inner
    wall -> floor -> axis. The foot ring stands on y = 0."""
    parts = profile_parts(p)
    return np.concatenate([parts["foot"], parts["outer"], parts["lip"], parts["inner"][::-1], parts["floor"]])


def convex_pieces(p: dict, max_pieces: int = _MAX_PIECES) -> list[trimesh.Trimesh]:
    """Convex collision pieces of the bowl :func:`build` makes (same metric frame).

    One piece is the floor with the foot ring (the recess under the floor is filled); the wall,
    lip included, is tiled into profile bands times angular sectors that leave the least cavity
    volume under the hulls within ``max_pieces``
    (:func:`~simdata.shapes._geometry.revolved_shell_pieces`). The inner side, up to the lip's top,
    is inset by ``_INSET_M`` (at most 40 % of the wall), so it lies within that distance of a piece
    while the pieces' chords reach less far into the cavity; the outer side and rim top are exact.
    """
    parts = profile_parts(p)
    return revolved_cup_pieces(
        np.concatenate([parts["floor"], parts["foot"]]), parts["outer"], parts["inner"], parts["lip"],
        sections=_SECTIONS, max_pieces=max_pieces, inset=min(_INSET_M, 0.4 * p["wall_thickness"]),
    )


def build(p: dict, rng: np.random.Generator) -> Built:
    """Metric bowl (y up, foot on y = 0, axis on y) with parts bowl / rim."""
    d = _dims(p)
    mesh = revolve_y(profile(p), sections=_SECTIONS)
    diag = float(np.linalg.norm(mesh.extents))
    lo, hi = categories.get(CATEGORY).diag_range_m
    if not lo <= diag <= hi:
        raise ValueError(f"bowl: parameters give a {diag:.3f} m box diagonal, outside [{lo}, {hi}] m")
    label = (mesh.triangles_center[:, 1] > d["wall_top"] + 1e-7).astype(np.int32)
    color = random_color(rng)
    paint_faces(mesh, label, np.stack([color, color]))
    return Built(
        mesh=mesh,
        face_parts=label,
        part_names=("bowl", "rim"),
        material={"metallic": 0.0, "roughness": float(rng.uniform(0.15, 0.7))},
        convex_pieces=convex_pieces(p),
    )
