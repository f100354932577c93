"""Mug: a revolved hollow cup (closed wall profile) unioned with a swept handle along +x.

Body: outer radius ``radius_bottom`` -> ``radius_top`` (linear) plus a ``bulge`` (barrel mugs),
rounded bottom edge, flat inner floor with a fillet, rounded lip; the profile is closed (outer wall,
lip, inner wall, floor), so the cup is watertight and hollow. Families: ``classic``, ``wide``
(cappuccino / soup mug), ``tapered`` (wider at the top), ``diner`` (wider at the bottom),
``barrel`` and ``espresso``.

Handle: a planar path in the xy-plane, z = 0, from an upper to a lower attachment height. It is a
superellipse half-curve (``handle_exponent`` 2: C / elliptic arc; 4-5: D-shaped) reaching
``handle_reach`` beyond the body wall, skewed by ``handle_skew`` (> 0 puts the fullest part high,
like an ear). The cross-section is an ellipse ``handle_thickness`` (in the path plane) by
``handle_width`` (along z). Both ends run horizontally into the wall and stop inside its thickness
(not in the cavity), so the manifold3d union leaves no gap and no stub inside the cup. The union's
face provenance labels the parts ``body`` / ``handle`` exactly.

The mug is mirror-symmetric through the xy-plane (z -> -z), with the body axis on the metric y axis
(x = z = 0): ``Built.body_axis_x = body_axis_z = 0``.

Collision pieces (:func:`convex_pieces`) come from the profile and the handle's rings in tens of
milliseconds: the base, the wall in bands times angular sectors, and up to five hulls of runs of
the handle's rings; they take under 1 % of a straight cup's cavity (3.5 % of a barrel's).
"""
from __future__ import annotations

import numpy as np
import trimesh

from simdata import categories
from simdata.shapes import Built
from simdata.shapes._geometry import (
    arc_points,
    elliptic_tube,
    paint_faces,
    random_color,
    revolve_y,
    revolved_cup_pieces,
    tube_convex_pieces,
    uniform,
    union_labelled,
)

CATEGORY = "mug"
FAMILIES = ("classic", "wide", "tapered", "diner", "barrel", "espresso")

PARAM_RANGES = {
    "family": (0, 0),  # one of FAMILIES (a string; check_params skips strings)
    "radius_bottom": (0.025, 0.07),  # m, outer body radius at the base
    "radius_top": (0.025, 0.07),  # m, outer body radius at the rim
    "bulge": (0.0, 0.01),  # m, extra radius at mid-height (barrel)
    "height": (0.05, 0.125),  # m
    "wall_thickness": (0.0025, 0.008),  # m
    "base_thickness": (0.003, 0.012),  # m
    "bottom_fillet": (0.001, 0.01),  # m, outer bottom edge radius
    "handle_top": (0.55, 0.95),  # upper attachment height, fraction of height
    "handle_bottom": (0.08, 0.5),  # lower attachment height, fraction of height
    "handle_reach": (0.012, 0.05),  # m, how far the handle stands off the wall
    "handle_exponent": (2.0, 5.0),  # 2: elliptic C, larger: squarer D
    "handle_skew": (-0.4, 0.4),  # fullness toward the top (> 0) or the bottom (< 0)
    "handle_thickness": (0.005, 0.014),  # m, cross-section in the path plane
    "handle_width": (0.005, 0.024),  # m, cross-section along z
}

_SECTIONS = 64  # even, so the revolved body is mirror-symmetric through the xy-plane
_TUBE_SECTIONS = 16
_MAX_PIECES = 44  # convex collision pieces, handle included (the cavity layer shrinks as 1 / count)
_MAX_HANDLE_PIECES = 5
_HANDLE_SAG_M = 0.0015  # how far a handle piece may bulge into the finger hole
_INSET_M = 0.0009  # inner-wall tolerance of the cup's pieces (< 1 mm, the coverage tolerance)


def sample_params(rng: np.random.Generator) -> dict:
    """Draw a family, then body and handle dimensions (metres)."""
    family = str(rng.choice(FAMILIES, p=[0.25, 0.35, 0.12, 0.1, 0.1, 0.08]))
    bulge = 0.0
    if family == "classic":
        rb = rt = uniform(rng, 0.041, 0.05)
        height = uniform(rng, 0.08, 0.105)
    elif family == "wide":
        rb = rt = uniform(rng, 0.052, 0.066)
        height = uniform(rng, 0.065, 0.09)
    elif family == "tapered":
        rb = uniform(rng, 0.036, 0.044)
        rt, height = rb + uniform(rng, 0.005, 0.012), uniform(rng, 0.08, 0.105)
    elif family == "diner":
        rt = uniform(rng, 0.04, 0.047)
        rb, height = rt + uniform(rng, 0.004, 0.01), uniform(rng, 0.075, 0.095)
    elif family == "barrel":
        rb = rt = uniform(rng, 0.039, 0.047)
        bulge, height = uniform(rng, 0.003, 0.008), uniform(rng, 0.08, 0.1)
    else:  # espresso
        rb = rt = uniform(rng, 0.034, 0.039)
        height = uniform(rng, 0.062, 0.075)
    # Sloped walls need a thicker wall for the handle ends to sit inside it (see _attachment_x).
    thickness = uniform(rng, 0.004, 0.006) if rb != rt else uniform(rng, 0.003, 0.0055)
    size = (height + rb + rt) / 0.18  # handle dimensions follow the cup's size
    handle_t = float(np.clip(size * uniform(rng, 0.006, 0.011), 0.005, 0.013))
    fillet = uniform(rng, 0.002, 0.007)
    # Attachments stay on the straight wall, below the lip and above the bottom fillet.
    top = min(uniform(rng, 0.72, 0.9), (height - thickness - 0.5 * handle_t - 0.001) / height)
    bottom = max(uniform(rng, 0.15, min(0.4, top - 0.3)), (fillet + 0.5 * handle_t + 0.001) / height)
    bottom = min(bottom, top - (2.5 * handle_t + 0.004) / height)  # a finger must fit through
    p = {
        "family": family,
        "radius_bottom": rb,
        "radius_top": rt,
        "bulge": bulge,
        "height": height,
        "wall_thickness": thickness,
        "base_thickness": uniform(rng, 0.005, 0.01),
        "bottom_fillet": fillet,
        "handle_top": top,
        "handle_bottom": bottom,
        "handle_reach": float(np.clip(size * uniform(rng, 0.022, 0.036), 0.014, 0.045)),
        "handle_exponent": uniform(rng, 2.0, 4.5),
        "handle_skew": uniform(rng, -0.25, 0.3),
        "handle_thickness": handle_t,
        "handle_width": float(np.clip(size * uniform(rng, 0.009, 0.02), 0.006, 0.022)),
    }
    # On a sloped wall the handle end's vertical cap spans different wall radii: thicken the wall
    # until a handle of a useful width can end inside it.
    while _max_handle_width(p) < 0.009 and p["wall_thickness"] < 0.0075:
        p["wall_thickness"] += 0.0005
    p["handle_width"] = min(p["handle_width"], _max_handle_width(p))
    return p


def _max_handle_width(p: dict, margin: float = 0.0012) -> float:
    """Widest handle (m) whose end caps stay inside the wall by ``margin`` at both attachments."""
    widths = []
    for frac in (p["handle_top"], p["handle_bottom"]):
        y = frac * p["height"]
        r = outer_radius(p, np.linspace(y - 0.5 * p["handle_thickness"], y + 0.5 * p["handle_thickness"], 5))
        inner = r.max() - p["wall_thickness"] + margin
        widths.append(2.0 * np.sqrt(max(r.min() ** 2 - inner**2, 0.0)))
    return float(min(widths))


def outer_radius(p: dict, y: np.ndarray) -> np.ndarray:
    """Outer body radius (m) at heights ``y`` (m) above the base, ignoring the fillet and lip."""
    s = np.clip(np.asarray(y, dtype=np.float64) / p["height"], 0.0, 1.0)
    return p["radius_bottom"] + (p["radius_top"] - p["radius_bottom"]) * s + p["bulge"] * np.sin(np.pi * s)


def profile_parts(p: dict) -> dict[str, np.ndarray]:
    """The profile's pieces, (K, 2) (radius, height) metres each: ``base`` (the axis under the cup),
    ``outer`` (bottom fillet and outer wall, up to the lip), ``lip`` (strictly between the walls),
    ``inner`` (floor fillet and inner wall, bottom-up) and ``floor`` (the inner floor's axis
    point). :func:`profile` joins them."""
    h, t, tb, f = p["height"], p["wall_thickness"], p["base_thickness"], p["bottom_fillet"]
    lip_y = h - 0.5 * t
    rb = float(outer_radius(p, np.array([f]))[0])
    y_out = np.linspace(f, lip_y, 28)
    bottom = arc_points((rb - f, f), f, -0.5 * np.pi, 0.0, 7)[:-1]
    outer = np.concatenate([bottom, np.stack([outer_radius(p, y_out), y_out], axis=1)])
    r_lip = float(outer_radius(p, np.array([lip_y]))[0])
    lip = arc_points((r_lip - 0.5 * t, lip_y), 0.5 * t, 0.0, np.pi, 11)[1:-1]
    fi = min(0.006, 0.5 * tb)  # inner floor fillet
    y_in = np.linspace(lip_y, tb + fi, 26)
    r_floor = float(outer_radius(p, np.array([tb + fi]))[0]) - t
    fillet = arc_points((r_floor - fi, tb + fi), fi, 0.0, -0.5 * np.pi, 7)[1:]
    inner_down = np.concatenate([np.stack([outer_radius(p, y_in) - t, y_in], axis=1), fillet])
    return {
        "base": np.array([[0.0, 0.0]]),
        "outer": outer,
        "lip": lip,
        "inner": inner_down[::-1],
        "floor": np.array([[0.0, tb]]),
    }


def profile(p: dict) -> np.ndarray:
    """(N, 2) closed (radius, height) outline in metres: axis -> base -> outer wall -> lip ->
    inner wall -> floor -> axis. The base stands on y = 0."""
    parts = profile_parts(p)
    return np.concatenate([parts["base"], parts["outer"], parts["lip"], parts["inner"][::-1], parts["floor"]])


def body_convex_pieces(p: dict, max_pieces: int) -> list[trimesh.Trimesh]:
    """Convex pieces of the revolved cup (metric frame of :func:`build`): the base, then the wall
    and lip in bands times angular sectors that leave the least cavity volume under the hulls
    (:func:`~simdata.shapes._geometry.revolved_shell_pieces`); the inner side is inset by
    ``_INSET_M`` (at most 40 % of the wall) so that the chords reach less far into the cavity."""
    parts = profile_parts(p)
    return revolved_cup_pieces(
        np.concatenate([parts["floor"], parts["base"]]), parts["outer"], parts["inner"], parts["lip"],
        sections=_SECTIONS, max_pieces=max_pieces, inset=min(_INSET_M, 0.4 * p["wall_thickness"]),
    )


def handle_convex_pieces(tube: trimesh.Trimesh, n_rings: int) -> list[trimesh.Trimesh]:
    """Hulls of runs of the handle tube's cross-section rings, split where the centre line bends
    more than ``_HANDLE_SAG_M`` away from a run's chord (so the finger hole stays open), the
    tolerance growing if that needs more than ``_MAX_HANDLE_PIECES``.

    ``tube`` is :func:`~simdata.shapes._geometry.elliptic_tube`'s output, whose vertices are the
    ``n_rings`` rings of ``_TUBE_SECTIONS`` points in path order, then the two cap centres.
    """
    if len(tube.vertices) != n_rings * _TUBE_SECTIONS + 2:
        raise ValueError("mug: the handle tube's vertices are not rings of _TUBE_SECTIONS points")
    rings = np.asarray(tube.vertices[: n_rings * _TUBE_SECTIONS]).reshape(n_rings, _TUBE_SECTIONS, 3)
    return tube_convex_pieces(rings, max_sag=_HANDLE_SAG_M, max_pieces=_MAX_HANDLE_PIECES)


def convex_pieces(p: dict, max_pieces: int = _MAX_PIECES) -> list[trimesh.Trimesh]:
    """Convex collision pieces of the mug :func:`build` makes (same metric frame): the handle's
    (:func:`handle_convex_pieces`) and the cup's (:func:`body_convex_pieces`) within the rest of
    ``max_pieces``."""
    path = handle_path(p)
    handle = handle_convex_pieces(_handle_tube(p, path), len(path))
    if max_pieces - len(handle) < 4:
        raise ValueError(
            f"mug: max_pieces={max_pieces} leaves {max_pieces - len(handle)} pieces for the cup after "
            f"{len(handle)} for the handle; the cup needs at least 4"
        )
    return body_convex_pieces(p, max_pieces - len(handle)) + handle


def _handle_tube(p: dict, path: np.ndarray) -> trimesh.Trimesh:
    return elliptic_tube(
        path,
        side=np.array([0.0, 0.0, 1.0]),
        half_widths=(0.5 * p["handle_thickness"], 0.5 * p["handle_width"]),
        sections=_TUBE_SECTIONS,
    )


def _attachment_x(p: dict, y: float) -> float:
    """x (m) where a handle end stops: inside the wall at every z of the handle's cross-section.

    The end cap spans z in [-w/2, w/2]; at |z| = w/2 the round wall's outer surface is at
    x = sqrt(R^2 - w^2/4), and its inner surface is nowhere further out than R - t (at z = 0).
    The cap goes midway between the two, so it penetrates the outer surface and stays out of the
    cavity.
    """
    half_t = 0.5 * p["handle_thickness"]
    ys = np.linspace(y - half_t, y + half_t, 5)
    r = outer_radius(p, ys)
    w2 = (0.5 * p["handle_width"]) ** 2
    outer = float(np.sqrt(np.maximum(r.min() ** 2 - w2, 0.0)))
    inner = float(r.max()) - p["wall_thickness"]
    if outer - inner < 0.0008:
        raise ValueError(
            "mug: handle_width too large for the body radius and wall_thickness: the handle end "
            "cannot sit inside the wall"
        )
    return 0.5 * (outer + inner)


def handle_path(p: dict, n: int = 48) -> np.ndarray:
    """(M, 3) centre line of the handle in the xy-plane (m): upper end -> lower end."""
    h = p["height"]
    y_top, y_bot = p["handle_top"] * h, p["handle_bottom"] * h
    yc, b = 0.5 * (y_top + y_bot), 0.5 * (y_top - y_bot)
    e = 2.0 / p["handle_exponent"]
    phi = np.linspace(0.0, np.pi, n)
    c, s = np.cos(phi), np.sin(phi)
    y = yc + b * np.sign(c) * np.abs(c) ** e
    reach = p["handle_reach"] * (1.0 + p["handle_skew"] * c)
    x = outer_radius(p, y) + reach * np.abs(s) ** e
    x0, x1 = _attachment_x(p, y_top), _attachment_x(p, y_bot)
    pts = np.concatenate([[[x0, y_top]], np.stack([x, y], axis=1)[1:-1], [[x1, y_bot]]])
    # Round off the superellipse's corners so the tube cannot fold over itself on the inside of
    # a bend (curvature radius below the half thickness): a few Laplacian passes, ends fixed.
    for _ in range(40):
        if _min_bend_radius(pts) > 0.75 * p["handle_thickness"]:
            break
        pts[1:-1] = 0.5 * pts[1:-1] + 0.25 * (pts[:-2] + pts[2:])
    return np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)


def _min_bend_radius(pts: np.ndarray) -> float:
    """Smallest radius of the circles through consecutive point triples of a 2D polyline."""
    a, b, c = pts[:-2], pts[1:-1], pts[2:]
    ab, bc, ca = (np.linalg.norm(u, axis=1) for u in (b - a, c - b, a - c))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        radius = ab * bc * ca / (2.0 * cross)
    return float(np.min(radius))


def _check(p: dict) -> None:
    if p["family"] not in FAMILIES:
        raise ValueError(f"mug: family must be one of {FAMILIES}, got {p['family']!r}")
    h, t = p["height"], p["wall_thickness"]
    r_min = min(p["radius_bottom"], p["radius_top"])
    if t > 0.3 * r_min:
        raise ValueError("mug: wall_thickness must be at most 0.3 * the smaller body radius")
    if p["base_thickness"] > 0.2 * h or p["bottom_fillet"] > 0.5 * r_min:
        raise ValueError("mug: base_thickness must be <= 0.2 * height, bottom_fillet <= 0.5 * radius")
    y_top, y_bot = p["handle_top"] * h, p["handle_bottom"] * h
    half = 0.5 * p["handle_thickness"]
    if y_top + half > h - t or y_bot - half < p["bottom_fillet"]:
        raise ValueError("mug: handle ends (with their thickness) must attach to the straight wall")
    if y_top - y_bot < 2.5 * p["handle_thickness"]:
        raise ValueError("mug: handle_top - handle_bottom too small for the handle thickness")
    if p["handle_reach"] * (1.0 - abs(p["handle_skew"])) < 1.2 * p["handle_thickness"]:
        raise ValueError("mug: handle_reach too small: the handle would leave no finger gap")


def build(p: dict, rng: np.random.Generator) -> Built:
    """Metric mug (y up, base on y = 0, body axis on y, handle toward +x) with parts body / handle."""
    _check(p)
    body = revolve_y(profile(p), sections=_SECTIONS)
    tube = _handle_tube(p, handle_path(p))
    mesh, source = union_labelled([body, tube])
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise ValueError("mug: the body/handle union is not a closed solid for these parameters")
    diag = float(np.linalg.norm(mesh.extents))
    lo, hi = categories.get(CATEGORY).diag_range_m
    if not lo <= diag <= hi:
        raise ValueError(f"mug: parameters give a {diag:.3f} m box diagonal, outside [{lo}, {hi}] m")
    label = (source == 1).astype(np.int32)
    body_rgba = random_color(rng)
    handle_rgba = body_rgba if rng.uniform() < 0.8 else random_color(rng)
    paint_faces(mesh, label, np.stack([body_rgba, handle_rgba]))
    return Built(
        mesh=mesh,
        face_parts=label,
        part_names=("body", "handle"),
        material={"metallic": 0.0, "roughness": float(rng.uniform(0.1, 0.6))},
        body_axis_x=0.0,
        body_axis_z=0.0,
        convex_pieces=convex_pieces(p),
    )
