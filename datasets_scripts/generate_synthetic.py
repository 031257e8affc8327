#!/usr/bin/env python
"""Generate the synthetic mini-ALFRED (docs/design.md 4.5) in the exact ALFRED json_2.1.0 layout.

    python datasets_scripts/generate_synthetic.py --out data/synthetic-alfred \
        [--num-train 160] [--num-valid 20] [--seed 0] [--num-floor-plans 12] \
        [--num-unseen-floor-plans 4] [--annotations-per-trial 3] [--workers N] [--no-render] [--overwrite]

Writes <out>/json_2.1.0/{train,valid_seen,valid_unseen}/<task>/<trial>/traj_data.json with raw_images/
and <out>/layouts/. Every option maps to an argument of liam_hf.synthetic.generate_synthetic_alfred;
the same options give byte-identical files.
"""

from __future__ import annotations

import argparse
import sys
import time

from liam_hf.synthetic import generate_synthetic_alfred


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line of this script (`argv` defaults to sys.argv)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output root (gets json_2.1.0/ and layouts/)")
    p.add_argument("--num-train", type=int, default=160, help="train trials (default %(default)s)")
    p.add_argument(
        "--num-valid",
        type=int,
        default=20,
        help="trials in each of valid_seen and valid_unseen (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-floor-plans", type=int, default=12, help="floor plans of train and valid_seen")
    p.add_argument("--num-unseen-floor-plans", type=int, default=4, help="floor plans of valid_unseen only")
    p.add_argument("--annotations-per-trial", type=int, default=3)
    p.add_argument(
        "--workers", type=int, default=None, help="processes writing trials (default: one per CPU core)"
    )
    p.add_argument(
        "--no-render", dest="render", action="store_false", help="write annotations without frames"
    )
    p.add_argument("--overwrite", action="store_true", help="replace json_2.1.0/ and layouts/ under --out")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Write the synthetic mini-ALFRED and print where and how long it took; returns the exit status."""
    args = parse_args(argv)
    start = time.perf_counter()
    try:
        root = generate_synthetic_alfred(
            args.out,
            num_train=args.num_train,
            num_valid=args.num_valid,
            seed=args.seed,
            num_floor_plans=args.num_floor_plans,
            num_unseen_floor_plans=args.num_unseen_floor_plans,
            annotations_per_trial=args.annotations_per_trial,
            render=args.render,
            overwrite=args.overwrite,
            workers=args.workers,
        )
    except (ValueError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    total = args.num_train + 2 * args.num_valid
    print(f"wrote {total} trials to {root} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
