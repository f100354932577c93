#!/usr/bin/env python
"""Recompute the shipped category shape priors (simdata/data/shape_prior.npy).

    python scripts/compute_prior.py [--instances 200] [--samples 2048] [--iterations 30] [--seed 0] [--out PATH]
"""
from __future__ import annotations

import argparse
import time

from simdata import prior
from simdata.utils.checks import check_fits_memory
from simdata.utils.cli import OneLineParser
from simdata.utils.outputs import check_output_file


def main(argv=None) -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                       error_prefix="compute_prior.py: ")
    ap.add_argument("--instances", type=int, default=200, help="training-split shapes per category")
    ap.add_argument("--samples", type=int, default=2048, help="surface samples per shape")
    ap.add_argument("--iterations", type=int, default=30, help="barycentre iterations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help=f"output .npy (default {prior.PRIOR_PATH})")
    args = ap.parse_args(argv)
    for name in ("instances", "samples", "iterations"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1")
    if args.seed < 0:
        ap.error(f"--seed must be non-negative, got {args.seed}")
    try:  # one category's (instances, samples, 3) float64 stack, twice (sampling), held at once
        check_fits_memory(2.0 * 24 * args.instances * args.samples, f"--instances {args.instances} x --samples {args.samples}")
    except ValueError as e:
        ap.error(str(e))
    if args.out is not None:
        try:
            check_output_file(args.out, "--out")
        except ValueError as e:
            ap.error(str(e))
    start = time.time()
    pri = prior.compute_prior(
        n_instances=args.instances, n_samples=args.samples, iterations=args.iterations, seed=args.seed,
        progress=lambda name: print(f"  {name}: done after {time.time() - start:.0f} s", flush=True),
    )
    path = prior.save_prior(pri, args.out)
    print(f"wrote {path} {pri.shape} in {time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
