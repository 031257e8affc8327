#!/usr/bin/env python
"""Convert raw ALFRED (json_2.1.0) splits into Parquet shards with declared features and a dataset card.

    python datasets_scripts/build_alfred.py --alfred-root /path/alfred --out data/alfred-parquet \
        --splits train valid_seen valid_unseen [--num-shards 8] [--skip-invalid] [--push-to-hub user/alfred]

Shard counts default to 8 per split (whole shards for 1, 2, 4 or 8 nodes x workers with
``split_dataset_by_node``); choose ``--num-shards`` as a multiple of nodes x DataLoader workers otherwise.
The build is written to a temporary folder and renamed to --out only when it succeeded.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from liam_hf.data.alfred import SPLITS
from liam_hf.data.parquet import DEFAULT_NUM_SHARDS, build_alfred_parquet


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line of this script (`argv` defaults to sys.argv)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--alfred-root", required=True, help="raw ALFRED folder (holding json_2.1.0/) or json_2.1.0 itself"
    )
    p.add_argument("--out", required=True, help="output folder (must not exist unless --overwrite)")
    p.add_argument("--splits", nargs="+", default=["train", "valid_seen", "valid_unseen"], choices=SPLITS)
    p.add_argument(
        "--num-shards",
        type=int,
        default=DEFAULT_NUM_SHARDS,
        help="shards per split; a multiple of nodes x workers (default %(default)s)",
    )
    p.add_argument(
        "--layouts-dir", default=None, help="FloorPlanN-layout.npy folder (default: <root>/layouts)"
    )
    p.add_argument("--annotations", choices=["all", "first"], default="all")
    p.add_argument(
        "--skip-invalid", action="store_true", help="skip bad trials and list them in build_report.json"
    )
    p.add_argument("--overwrite", action="store_true", help="replace --out (atomically) if it exists")
    p.add_argument(
        "--push-to-hub", default=None, metavar="REPO", help="upload the build to this dataset repo"
    )
    p.add_argument("--private", action="store_true", help="create the Hub repo private")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Build the Parquet shards and print the build report; returns the exit status."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    report = build_alfred_parquet(
        args.alfred_root,
        args.out,
        args.splits,
        num_shards=args.num_shards,
        layouts_dir=args.layouts_dir,
        skip_invalid=args.skip_invalid,
        annotations=args.annotations,
        overwrite=args.overwrite,
        push_to_hub=args.push_to_hub,
        private=args.private,
    )
    summary = {s: {k: v for k, v in i.items() if k != "rows_per_shard"} for s, i in report["splits"].items()}
    print(
        json.dumps(
            {
                "out": args.out,
                "seconds": report["seconds"],
                "splits": summary,
                "skipped": len(report["skipped"]),
                "unknown_objects": report["unknown_objects"],
            },
            indent=2,
        )
    )
    for entry in report["skipped"]:
        print(f"skipped {entry['split']} {entry['file']}: {entry['reason']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
