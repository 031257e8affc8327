"""Time the text cache: every word (or sentence) of the given splits through a row's CLIP text tower, once.

    python scripts/build_text_cache.py --data_source /path/to/alfred [--config
        configs/alfred_lang_actions.yaml] [--splits train valid_seen valid_unseen] [--root DIR] [--out
        results/text_cache_build.json]

The backbone is built exactly as `train` builds it for that config and seed (so the folder it fills is the
one training and evaluation then read). `--root` defaults to a fresh temporary folder, so the figure is a
build from nothing; point it at the shared cache (`$LIAM_HF_TEXT_CACHE`) to fill that instead.
Writes the timings (seconds to split the instructions into units, to encode them, in total) as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from alfred_no_pixels import CONFIGS, REPO, cpu_model


def main(argv: list[str] | None = None) -> int:
    """Encode the text units of the chosen splits into a fresh text cache and write its timings; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data_source", required=True)
    parser.add_argument("--config", default=str(CONFIGS / "alfred_lang_actions.yaml"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--splits", nargs="+", default=["train", "valid_seen", "valid_unseen"])
    parser.add_argument("--root", default=None, help="cache root (default: a fresh temporary folder)")
    parser.add_argument("--out", default=str(REPO / "results" / "text_cache_build.json"))
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    from liam_hf.config_files import load_config
    from liam_hf.data.rows import load_rows
    from liam_hf.data.text_cache import TextFeatureStore, distinct_units, encode_missing
    from liam_hf.training.config import TrainConfig
    from liam_hf.training.trainer import build_model

    cfg = load_config(TrainConfig, args.config, {"data_source": args.data_source, "seed": args.seed})
    torch.manual_seed(cfg.seed)
    model, processor = build_model(cfg)
    model.eval()
    granularity = model.config.language_granularity
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.root) if args.root else Path(tmp)
        start = time.perf_counter()
        rows = [load_rows(args.data_source, s).select_columns(["goal", "instructions"]) for s in args.splits]
        num_rows = sum(len(r) for r in rows)
        units: dict[str, None] = {}
        for r in rows:
            units.update(dict.fromkeys(distinct_units(r, processor, granularity)))
        split_s = time.perf_counter() - start
        store = TextFeatureStore.for_encoder(model, processor, root)
        ids = np.asarray(processor.tokenize_units(list(units)), dtype=np.int64)
        encoded = encode_missing(store, ids, model)
        total = time.perf_counter() - start
    result = {
        "splits": args.splits,
        "annotations": num_rows,
        "granularity": granularity,
        "distinct_units": len(units),
        "encoded": encoded,
        "seconds_reading_and_splitting": round(split_s, 1),
        "seconds_encoding": round(total - split_s, 1),
        "seconds_total": round(total, 1),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "cpu": cpu_model(),
        "command": "python scripts/build_text_cache.py " + " ".join(argv or sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
