"""Bottle: a solid lathe profile with base fillet, body, shoulder, neck, optional neck ring, and cap.

Families (``family`` parameter) follow what ShapeNet's and REAL275's bottles look like:

* ``water``: cylinder with optional horizontal ribs, round shoulder, short neck, support ring, screw cap;
* ``wine``: tall cylinder, rounded shoulder tapering into a long neck, foil capsule;
* ``soda``: PET bottle with a waist, long conical shoulder, short neck with support ring, cap;
* ``shampoo``: short body, abrupt shoulder, short wide neck and a large flip cap;
* ``beer``: short body, long S-shaped shoulder into the neck, crown cap over a lip bead.

The shoulder is a cubic Bezier from the body wall (vertical tangent) to the neck (vertical tangent);
``shoulder_k1`` / ``shoulder_k2`` move its inner control points, so one curve spans round, conical and
S-shaped shoulders. Everything is rotationally symmetric about y (the category's symmetry), solid and
watertight. Parts: ``body`` (base, body, shoulder), ``neck`` (neck and its ring), ``cap`` (the cap
from its lower rim up), so a grasp planner can target the neck or cap; their metric radius and
height are in ``params`` (metres).
"""
from __future__ import annotations

import numpy as np

from simdata import categories
from simdata.shapes import Built
from simdata.shapes._geometry import (
    arc_points,
    lathe_convex_pieces,
    paint_faces,
    random_color,
    revolve_y,
    uniform,
)

CATEGORY = "bottle"
FAMILIES = ("water", "wine", "soda", "shampoo", "beer")

PARAM_RANGES = {
    "family": (0, 0),  # one of FAMILIES (a string; check_params skips strings)
    "body_radius": (0.02, 0.058),  # m
    "body_height": (0.07, 0.23),  # m, base to the start of the shoulder
    "base_fillet": (0.001, 0.015),  # m, rounded bottom edge
    "waist_depth": (0.0, 0.12),  # fraction of body_radius lost at the waist
    "waist_position": (0.3, 0.7),  # fraction of body_height
    "rib_count": (0, 10),  # horizontal grooves on the body
    "rib_depth": (0.0, 0.004),  # m
    "shoulder_height": (0.008, 0.09),  # m
    "shoulder_k1": (0.05, 0.95),  # Bezier handle at the body side (fraction of shoulder_height)
    "shoulder_k2": (0.05, 0.95),  # Bezier handle at the neck side
    "neck_radius": (0.008, 0.02),  # m
    "neck_height": (0.004, 0.11),  # m, shoulder top to cap bottom
    "ring_width": (0.0, 0.007),  # m, radial overhang of a neck ring / lip bead (0: none)
    "ring_height": (0.001, 0.004),  # m
    "cap_radius": (0.008, 0.045),  # m
    "cap_height": (0.004, 0.06),  # m
}

_SECTIONS = 48


def sample_params(rng: np.random.Generator) -> dict:
    """Draw a family, then its dimensions (metres)."""
    family = str(rng.choice(FAMILIES, p=[0.3, 0.15, 0.2, 0.25, 0.1]))
    p = {"family": family, "waist_depth": 0.0, "waist_position": 0.5, "rib_count": 0, "rib_depth": 0.0}
    if family == "water":
        r = uniform(rng, 0.033, 0.048)
        neck_r = uniform(rng, 0.012, 0.015)
        ribs = int(rng.integers(0, 9))
        p.update(
            body_radius=r, body_height=uniform(rng, 0.11, 0.18), base_fillet=uniform(rng, 0.003, 0.008),
            waist_depth=uniform(rng, 0.0, 0.06), waist_position=uniform(rng, 0.35, 0.65),
            rib_count=ribs, rib_depth=uniform(rng, 0.0008, 0.002) if ribs else 0.0,
            shoulder_height=uniform(rng, 0.03, 0.06), shoulder_k1=uniform(rng, 0.5, 0.9), shoulder_k2=uniform(rng, 0.1, 0.4),
            neck_radius=neck_r, neck_height=uniform(rng, 0.008, 0.016), ring_width=uniform(rng, 0.003, 0.005),
            ring_height=uniform(rng, 0.001, 0.002), cap_radius=neck_r + uniform(rng, 0.001, 0.002),
            cap_height=uniform(rng, 0.010, 0.020),
        )  # fmt: skip
    elif family == "wine":
        neck_r = uniform(rng, 0.0125, 0.015)
        p.update(
            body_radius=uniform(rng, 0.036, 0.045), body_height=uniform(rng, 0.13, 0.18), base_fillet=uniform(rng, 0.004, 0.01),
            shoulder_height=uniform(rng, 0.03, 0.06), shoulder_k1=uniform(rng, 0.4, 0.9), shoulder_k2=uniform(rng, 0.3, 0.7),
            neck_radius=neck_r, neck_height=uniform(rng, 0.03, 0.06), ring_width=uniform(rng, 0.0, 0.001),
            ring_height=uniform(rng, 0.002, 0.004), cap_radius=neck_r + uniform(rng, 0.0005, 0.0012),
            cap_height=uniform(rng, 0.035, 0.055),
        )  # fmt: skip
    elif family == "soda":
        neck_r = uniform(rng, 0.0125, 0.014)
        p.update(
            body_radius=uniform(rng, 0.034, 0.056), body_height=uniform(rng, 0.11, 0.19), base_fillet=uniform(rng, 0.006, 0.014),
            waist_depth=uniform(rng, 0.04, 0.10), waist_position=uniform(rng, 0.4, 0.65),
            shoulder_height=uniform(rng, 0.045, 0.085), shoulder_k1=uniform(rng, 0.25, 0.55),
            shoulder_k2=uniform(rng, 0.2, 0.5), neck_radius=neck_r, neck_height=uniform(rng, 0.008, 0.015),
            ring_width=uniform(rng, 0.003, 0.005), ring_height=uniform(rng, 0.0012, 0.002),
            cap_radius=neck_r + uniform(rng, 0.0012, 0.002), cap_height=uniform(rng, 0.012, 0.017),
        )  # fmt: skip
    elif family == "shampoo":
        r = uniform(rng, 0.034, 0.052)
        neck_r = uniform(rng, 0.010, 0.016)
        p.update(
            body_radius=r, body_height=uniform(rng, 0.10, 0.17), base_fillet=uniform(rng, 0.005, 0.015),
            waist_depth=uniform(rng, 0.0, 0.05), waist_position=uniform(rng, 0.4, 0.6),
            shoulder_height=uniform(rng, 0.012, 0.03), shoulder_k1=uniform(rng, 0.6, 0.9), shoulder_k2=uniform(rng, 0.05, 0.3),
            neck_radius=neck_r, neck_height=uniform(rng, 0.005, 0.012), ring_width=0.0,
            ring_height=0.002, cap_radius=max(neck_r + 0.002, uniform(rng, 0.5, 0.85) * r),
            cap_height=uniform(rng, 0.02, 0.04),
        )  # fmt: skip
    else:  # beer
        neck_r = uniform(rng, 0.011, 0.0135)
        p.update(
            body_radius=uniform(rng, 0.030, 0.034), body_height=uniform(rng, 0.11, 0.14), base_fillet=uniform(rng, 0.003, 0.007),
            shoulder_height=uniform(rng, 0.05, 0.08), shoulder_k1=uniform(rng, 0.3, 0.6), shoulder_k2=uniform(rng, 0.5, 0.9),
            neck_radius=neck_r, neck_height=uniform(rng, 0.02, 0.04), ring_width=uniform(rng, 0.001, 0.002),
            ring_height=uniform(rng, 0.002, 0.003), cap_radius=neck_r + uniform(rng, 0.0015, 0.0025),
            cap_height=uniform(rng, 0.006, 0.008),
        )  # fmt: skip
    return p


def _check(p: dict) -> None:
    """Reject parameter combinations that would not make a bottle (ValueError names the parameters)."""
    if p["family"] not in FAMILIES:
        raise ValueError(f"bottle: family must be one of {FAMILIES}, got {p['family']!r}")
    r, neck_r = p["body_radius"], p["neck_radius"]
    if neck_r > 0.9 * r:
        raise ValueError(f"bottle: neck_radius={neck_r} must be at most 0.9 * body_radius={r}")
    if not neck_r <= p["cap_radius"] <= r:
        raise ValueError(f"bottle: cap_radius={p['cap_radius']} must lie in [neck_radius, body_radius]")
    if neck_r + p["ring_width"] > r:
        raise ValueError("bottle: neck_radius + ring_width must not exceed body_radius")
    if p["base_fillet"] > 0.5 * min(r, p["body_height"]):
        raise ValueError("bottle: base_fillet must be at most half the body radius and height")
    if p["waist_depth"] * r + p["rib_depth"] > 0.3 * r:
        raise ValueError("bottle: waist_depth * body_radius + rib_depth must stay below 0.3 * body_radius")
    if p["ring_width"] > 0 and p["ring_height"] + 0.001 > 0.8 * p["neck_height"]:
        raise ValueError("bottle: ring_height does not fit on the neck (neck_height too small)")
    if int(p["rib_count"]) != p["rib_count"]:
        raise ValueError(f"bottle: rib_count must be an integer, got {p['rib_count']!r}")


def _heights(p: dict) -> dict[str, float]:
    shoulder_y = p["body_height"]
    neck_y = shoulder_y + p["shoulder_height"]
    cap_y = neck_y + p["neck_height"]
    return {"shoulder": shoulder_y, "neck": neck_y, "cap": cap_y, "top": cap_y + p["cap_height"]}


def _body_radius(p: dict, y: np.ndarray) -> np.ndarray:
    """Outer radius of the body section at heights ``y`` (m): waist and ribs cut into the cylinder."""
    r, h = p["body_radius"], p["body_height"]
    radius = np.full_like(y, r)
    if p["waist_depth"] > 0:
        # A smooth cos² dip a third of the body high: PET bottles' grip waist.
        u = np.clip((y - p["waist_position"] * h) / (0.35 * h), -1.0, 1.0)
        radius -= p["waist_depth"] * r * np.cos(0.5 * np.pi * u) ** 2
    n_ribs = int(p["rib_count"])
    if n_ribs and p["rib_depth"] > 0:
        lo, hi = 0.15 * h, 0.85 * h
        u = np.clip((y - lo) / (hi - lo), 0.0, 1.0)
        groove = 0.5 - 0.5 * np.cos(2.0 * np.pi * n_ribs * u)
        radius -= p["rib_depth"] * np.where((y > lo) & (y < hi), groove, 0.0)
    return radius


def profile(p: dict) -> np.ndarray:
    """(N, 2) (radius, height) outline, from the axis at the bottom to the axis at the top (metres)."""
    r, f = p["body_radius"], p["base_fillet"]
    hs = _heights(p)
    pts = [np.array([[0.0, 0.0]])]
    pts.append(arc_points((r - f, f), f, -0.5 * np.pi, 0.0, 7))
    n_body = 24 + 8 * int(p["rib_count"])
    yb = np.linspace(f, hs["shoulder"], n_body)[1:]
    pts.append(np.stack([_body_radius(p, yb), yb], axis=1))
    # Shoulder: cubic Bezier with vertical tangents at both ends.
    r0 = float(_body_radius(p, np.array([hs["shoulder"]]))[0])
    y0, y1, nr = hs["shoulder"], hs["neck"], p["neck_radius"]
    ctrl = np.array(
        [[r0, y0], [r0, y0 + p["shoulder_k1"] * (y1 - y0)], [nr, y1 - p["shoulder_k2"] * (y1 - y0)], [nr, y1]]
    )
    t = np.linspace(0.0, 1.0, 20)[1:, None]
    bez = ((1 - t) ** 3) * ctrl[0] + 3 * ((1 - t) ** 2) * t * ctrl[1] + 3 * (1 - t) * t**2 * ctrl[2]
    pts.append(bez + t**3 * ctrl[3])
    if p["ring_width"] > 0:
        # Neck ring (PET support ring, or a wine/beer lip bead) just below the cap.
        top = hs["cap"] - 0.3 * p["ring_height"] if p["family"] in ("wine", "beer") else hs["cap"] - 0.002
        top = min(top, hs["cap"])
        bot = top - p["ring_height"]
        rr = nr + p["ring_width"]
        pts.append(np.array([[nr, bot], [rr, bot + 0.2 * p["ring_height"]], [rr, top], [nr, top]]))
    cr, ch = p["cap_radius"], p["cap_height"]
    ce = min(0.0015, 0.3 * ch, 0.3 * cr)  # rounded cap edge
    pts.append(np.array([[nr, hs["cap"]], [cr, hs["cap"]]]))
    pts.append(np.array([[cr, hs["top"] - ce]]))
    pts.append(arc_points((cr - ce, hs["top"] - ce), ce, 0.0, 0.5 * np.pi, 5))
    pts.append(np.array([[0.0, hs["top"]]]))
    out = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-7])
    return out[keep]


def _cut_heights(p: dict) -> np.ndarray:
    """Slab boundaries for the convex pieces: at every turn between convex and concave outline."""
    hs = _heights(p)
    h = p["body_height"]
    cuts = [0.0, p["base_fillet"], hs["shoulder"], hs["neck"], hs["cap"], hs["top"]]
    if p["waist_depth"] > 0:
        w = p["waist_position"] * h
        cuts += [w - 0.2 * h, w, w + 0.2 * h]
    if int(p["rib_count"]) and p["rib_depth"] > 0:
        cuts += list(np.linspace(0.15 * h, 0.85 * h, int(p["rib_count"]) + 1))
    cuts += list(hs["shoulder"] + np.array([0.35, 0.7]) * p["shoulder_height"])
    if p["ring_width"] > 0:
        cuts += [hs["cap"] - 0.002 - p["ring_height"]]
    cuts = np.unique(np.clip(np.round(cuts, 6), 0.0, hs["top"]))
    return cuts[np.concatenate([[True], np.diff(cuts) > 5e-4])]


def build(p: dict, rng: np.random.Generator) -> Built:
    """Metric bottle (y up, base at y = 0, axis on y) with parts body / neck / cap."""
    _check(p)
    prof = profile(p)
    mesh = revolve_y(prof, sections=_SECTIONS)
    diag = float(np.linalg.norm(mesh.extents))
    lo, hi = categories.get(CATEGORY).diag_range_m
    if not lo <= diag <= hi:
        raise ValueError(f"bottle: parameters give a {diag:.3f} m box diagonal, outside [{lo}, {hi}] m")
    hs = _heights(p)
    y = mesh.triangles_center[:, 1]
    # The cap's underside annulus lies exactly at cap height: a small tolerance puts it in the cap.
    label = np.where(y < hs["neck"], 0, np.where(y < hs["cap"] - 1e-6, 1, 2))
    body_rgba = random_color(rng)
    if p["family"] == "wine":
        body_rgba = random_color(rng, saturation=(0.4, 0.9), value=(0.1, 0.35))
    paint_faces(mesh, label, np.stack([body_rgba, body_rgba, random_color(rng)]))
    glossy = p["family"] in ("wine", "beer", "water", "soda")
    return Built(
        mesh=mesh,
        face_parts=label,
        part_names=("body", "neck", "cap"),
        material={
            "metallic": 0.0,
            "roughness": float(rng.uniform(0.05, 0.25) if glossy else rng.uniform(0.3, 0.6)),
        },
        convex_pieces=lathe_convex_pieces(prof, _cut_heights(p), sections=24),
    )
