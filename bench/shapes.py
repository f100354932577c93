#!/usr/bin/env python
"""Shape generation speed: instances per second for each category (mesh only, and with collision parts).

    python bench/shapes.py [--n 20]
"""
from __future__ import annotations

import argparse
import time

from simdata import categories, shapes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20, help="instances per category")
    args = ap.parse_args()
    print(f"{'category':10s} {'mesh inst/s':>12s} {'+collision inst/s':>18s} {'faces':>7s} {'parts':>6s}")
    for name in categories.NAMES:
        t0 = time.perf_counter()
        insts = [shapes.generate(name, s) for s in range(args.n)]
        t_mesh = time.perf_counter() - t0
        n_coll = max(1, args.n // 4)
        t0 = time.perf_counter()
        parts = [len(shapes.generate(name, 1000 + s).collision_parts) for s in range(n_coll)]
        t_coll = time.perf_counter() - t0
        faces = sum(len(i.mesh.faces) for i in insts) / len(insts)
        print(f"{name:10s} {args.n / t_mesh:12.1f} {n_coll / t_coll:18.2f} {faces:7.0f} {sum(parts) / n_coll:6.1f}")


if __name__ == "__main__":
    main()
