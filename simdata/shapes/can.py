"""Can: a closed cylinder with rolled rims, a necked-in top and a domed base.

Families range from slim energy-drink cans through soda cans to squat food tins, by aspect ratio.
Solid, so the mesh is watertight. Rotationally symmetric about y.
"""
from __future__ import annotations

import numpy as np

from simdata.shapes import Built
from simdata.shapes._geometry import concatenate_parts, random_color, revolve_y

CATEGORY = "can"

PARAM_RANGES = {
    "radius": (0.025, 0.055),  # m
    "height": (0.08, 0.20),  # m
    "neck_inset": (0.0, 0.3),  # fraction of the radius lost at the top neck
    "neck_height": (0.0, 0.25),  # fraction of the height taken by the neck taper
    "rim_radius": (0.0008, 0.003),  # m, the rolled rim's bead
    "base_taper": (0.0, 0.2),  # fraction of the radius lost at the bottom chamfer
}


def sample_params(rng: np.random.Generator) -> dict[str, float]:
    family = rng.choice(["soda", "slim", "food", "tall"], p=[0.4, 0.2, 0.25, 0.15])
    if family == "soda":
        radius, height = rng.uniform(0.031, 0.035), rng.uniform(0.11, 0.135)
        neck_inset, neck_height = rng.uniform(0.12, 0.22), rng.uniform(0.06, 0.12)
    elif family == "slim":
        radius, height = rng.uniform(0.026, 0.030), rng.uniform(0.13, 0.17)
        neck_inset, neck_height = rng.uniform(0.05, 0.15), rng.uniform(0.04, 0.1)
    elif family == "tall":
        radius, height = rng.uniform(0.032, 0.036), rng.uniform(0.15, 0.19)
        neck_inset, neck_height = rng.uniform(0.1, 0.2), rng.uniform(0.05, 0.1)
    else:
        radius, height = rng.uniform(0.036, 0.052), rng.uniform(0.085, 0.13)
        neck_inset, neck_height = 0.0, 0.0
    return {
        "radius": float(radius),
        "height": float(height),
        "neck_inset": float(neck_inset),
        "neck_height": float(neck_height),
        "rim_radius": float(rng.uniform(0.001, 0.0025)),
        "base_taper": float(rng.uniform(0.05, 0.15)),
    }


def profile(p: dict[str, float]) -> np.ndarray:
    """(N, 2) (radius, height) profile from the axis at the bottom to the axis at the top."""
    r, h, rim = p["radius"], p["height"], p["rim_radius"]
    top_r = r * (1.0 - p["neck_inset"])
    base_r = r * (1.0 - p["base_taper"])
    neck_h = p["neck_height"] * h
    base_h = 0.04 * h
    pts = [(0.0, 0.006 * h), (base_r * 0.85, 0.0), (base_r, 0.0)]
    pts += [(r, base_h)]  # bottom chamfer up to the body
    pts += [(r, h - neck_h - rim * 2)]
    if neck_h > 0:
        pts += [(0.5 * (r + top_r), h - 0.5 * neck_h), (top_r, h - rim * 2)]
    # rolled top rim: a small bead around the lid
    theta = np.linspace(-np.pi / 2, np.pi / 2, 7)
    cx, cy = top_r - rim * 0.2, h - rim
    pts += [(cx + rim * np.cos(t), cy + rim * np.sin(t)) for t in theta]
    pts += [(top_r - 2.5 * rim, h - 0.5 * rim), (top_r - 3 * rim, h - 3 * rim), (0.0, h - 3 * rim)]
    return np.array(pts)


def build(p: dict[str, float], rng: np.random.Generator) -> Built:
    body = revolve_y(profile(p), sections=48)
    color = random_color(rng)
    mesh, face_parts, names = concatenate_parts([("body", body, color)])
    return Built(
        mesh=mesh,
        face_parts=face_parts,
        part_names=names,
        material={"metallic": float(rng.uniform(0.3, 0.8)), "roughness": float(rng.uniform(0.2, 0.6))},
        # A can is convex but for its shallow neck and base dome: one hull is an exact-enough
        # collision shape and saves a V-HACD run (about 1.5 s) per instance.
        convex_pieces=[mesh.convex_hull],
    )
