#!/usr/bin/env python
"""Measure the data pipeline on the real annotations (docs/design.md 4, issue 3).

Writes benchmarks/build_alfred_bench.json.

1. Converting all train + valid annotations to Parquet with datasets_scripts/build_alfred.py, in a child
   process under ``/usr/bin/time -v`` (wall time and peak RSS; limits: 10 min, 4 GB).
2. Streaming the built shards (rows/s, one process).
3. Semantic maps per episode (ms, 4 base channels and with 8 object channels) over valid_seen trials.
4. The raw reader: ``load_alfred`` of train without the datasets cache (s).
5. Streaming rows with frames: 40 synthetic trials (300 x 300 frames), with and without decoding them.

    python benchmarks/build_alfred_bench.py [--alfred-root /work/shared/alfred] [--work /tmp/alfred-bench]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def time_v(cmd: list[str]) -> dict:
    """Run cmd under /usr/bin/time -v; wall seconds and peak RSS (MiB) of the child."""
    if shutil.which("/usr/bin/time") is None:
        import resource

        start = time.time()
        subprocess.run(cmd, check=True)
        rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        return {"wall_s": round(time.time() - start, 2), "peak_rss_mib": round(rss_kb / 1024, 1)}
    start = time.time()
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, check=False)
    wall = time.time() - start
    if proc.returncode:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"command failed ({proc.returncode}): {' '.join(cmd)}")
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    return {"wall_s": round(wall, 2), "peak_rss_mib": round(rss / 1024, 1), "stdout": proc.stdout[-2000:]}


def measure_build(alfred_root: str, out: Path) -> dict:
    """Wall time and peak memory of build_alfred.py over the real train + valid annotations."""
    cmd = [
        sys.executable,
        str(ROOT / "datasets_scripts" / "build_alfred.py"),
        "--alfred-root",
        alfred_root,
        "--out",
        str(out),
        "--splits",
        "train",
        "valid_seen",
        "valid_unseen",
    ]
    build = time_v(cmd)
    build["command"] = " ".join(["/usr/bin/time -v python", *cmd[1:]])
    report = json.loads((out / "build_report.json").read_text())
    build["rows"] = {s: i["rows"] for s, i in report["splits"].items()}
    build["bytes_on_disk"] = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    build["within_limits"] = build["wall_s"] <= 600 and build["peak_rss_mib"] <= 4096
    build.pop("stdout", None)
    return build


def measure_reading(alfred_root: str, parquet: Path, work: Path) -> dict:
    """Streaming the Parquet train split, the raw reader uncached, and map rasterisation per episode."""
    from liam_hf.data.alfred import load_alfred
    from liam_hf.data.maps import semantic_maps

    results: dict = {}
    start, n = time.time(), 0
    for _ in load_alfred(parquet, "train", streaming=True):
        n += 1
    dt = time.time() - start
    results["stream_parquet_train"] = {"rows": n, "seconds": round(dt, 2), "rows_per_s": round(n / dt)}
    start = time.time()
    ds = load_alfred(alfred_root, "train", cache_dir=str(work / "hf-cache"))
    results["load_alfred_raw_train_uncached_s"] = round(time.time() - start, 2)
    assert len(ds) == 21025, len(ds)
    rows = list(load_alfred(alfred_root, "valid_seen", annotations="first", cache_dir=str(work / "hf-cache")))
    classes = ("Cabinet", "Drawer", "Fridge", "Microwave", "Mug", "Apple", "Knife", "Box")
    for name, objs in (("maps_ms_per_episode_4ch", ()), ("maps_ms_per_episode_12ch", classes)):
        start = time.time()
        steps = sum(semantic_maps(r, object_classes=objs).shape[0] for r in rows)
        dt = time.time() - start
        results[name] = {
            "episodes": len(rows),
            "mean_steps": round(steps / len(rows), 1),
            "ms_per_episode": round(1000 * dt / len(rows), 1),
        }
    return results


def measure_frames(work: Path) -> dict:
    """Streaming rows with pixels: the synthetic mini-ALFRED (300 x 300 frames) through the same build."""
    from liam_hf.data.alfred import load_alfred
    from liam_hf.data.parquet import build_alfred_parquet
    from liam_hf.synthetic import generate_synthetic_alfred

    syn = generate_synthetic_alfred(work / "synthetic", num_train=40, num_valid=4, seed=0, overwrite=True)
    build_alfred_parquet(syn, work / "synthetic-parquet", ["train"], num_shards=4, overwrite=True)
    results: dict = {}
    for decode in (False, True):
        start, n, frames = time.time(), 0, 0
        for row in load_alfred(work / "synthetic-parquet", "train", streaming=True):
            n += 1
            frames += len(row["frames"])
            if decode:
                for im in row["frames"]:
                    im.load()
        dt = time.time() - start
        key = "stream_synthetic_frames_decoded" if decode else "stream_synthetic_frames"
        results[key] = {
            "rows": n,
            "frames": frames,
            "seconds": round(dt, 2),
            "rows_per_s": round(n / dt, 1),
            "frames_per_s": round(frames / dt),
        }
    return results


def main() -> None:
    """Run every measurement and write the JSON."""
    p = argparse.ArgumentParser()
    p.add_argument("--alfred-root", default="/work/shared/alfred")
    p.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    p.add_argument("--output", default=str(ROOT / "benchmarks" / "build_alfred_bench.json"))
    args = p.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="alfred-bench-"))
    out = work / "alfred-parquet"
    shutil.rmtree(out, ignore_errors=True)
    results: dict = {
        "machine": f"{platform.node()} {os.cpu_count()} CPUs",
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "convert_train_valid": measure_build(args.alfred_root, out),
    }
    results.update(measure_reading(args.alfred_root, out, work))
    results.update(measure_frames(work))
    Path(args.output).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(results, indent=2))
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
