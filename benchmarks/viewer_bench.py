"""Size and opening time of a viewer page for ALFRED's longest episode (235 steps), in headless Chromium.

The episode is the longest trial of the real train split (found by scanning the annotations). The real
annotations have no pixels, so besides the annotation-only page (what `liam view` writes for them) the
script measures the same episode with 235 frames attached: frames rendered by the synthetic generator, and
300 x 300 crops of a photograph (matplotlib's sample `grace_hopper.jpg`), which is more detailed than an
AI2-THOR frame and so errs on the large side. Opening time = from the navigation request until the page has
drawn its first step and its frame (`document.body.dataset.ready` and the frame image complete), over
`--repeats` opens in one browser (first, min, median, max); `page_ready_s` is the page's own clock
(`performance.now()` from navigation start to its first step drawn), free of the polling's latency.

    python benchmarks/viewer_bench.py --alfred /work/shared/alfred --out benchmarks/viewer_bench.json
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

READY = "document.body.dataset.ready === '1' && document.getElementById('frame').complete"
OBJECT_CLASSES = ("Lettuce", "Knife", "Fridge", "CounterTop", "DiningTable", "Sink")


def longest_trial(json_root: Path, split: str = "train") -> tuple[Path, int]:
    """The trial folder with the most low actions in a split, and its episode length (+1 for stop)."""
    best: tuple[int, str] = (0, "")
    for f in sorted(glob.glob(str(json_root / split / "*" / "*" / "traj_data.json"))):
        with open(f, encoding="utf-8") as fh:
            n = len(json.load(fh)["plan"]["low_actions"]) + 1
        if n > best[0]:
            best = (n, f)
    return Path(best[1]).parent, best[0]


def single_trial_root(alfred: Path, trial: Path, tmp: Path) -> Path:
    """A json_2.1.0 tree holding only `trial` (symlinked), with the real layouts beside it."""
    rel = trial.relative_to(alfred / "json_2.1.0")
    (tmp / "json_2.1.0" / rel.parent).mkdir(parents=True)
    os.symlink(trial, tmp / "json_2.1.0" / rel)
    os.symlink(alfred / "layouts", tmp / "layouts")
    return tmp


def synthetic_frames(tmp: Path, n: int) -> list[Image.Image]:
    """`n` frames rendered by the synthetic generator (episodes concatenated, cycled)."""
    from liam_hf.data import load_alfred
    from liam_hf.synthetic import generate_synthetic_alfred

    root = generate_synthetic_alfred(tmp / "synthetic", num_train=1, num_valid=4, seed=0, num_floor_plans=2)
    rows = load_alfred(root, "valid_seen", annotations="first")
    frames = [f for i in range(len(rows)) for f in rows[i]["frames"]]
    return [frames[i % len(frames)].convert("RGB") for i in range(n)]


def photo_frames(n: int, size: int = 300, seed: int = 0) -> list[Image.Image]:
    """`n` random `size` crops (at random scales) of a photograph."""
    import matplotlib.cbook

    with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as fh:
        photo = Image.open(fh).convert("RGB")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        side = int(rng.integers(size // 2, min(photo.size)))
        x, y = int(rng.integers(0, photo.width - side)), int(rng.integers(0, photo.height - side))
        out.append(photo.crop((x, y, x + side, y + side)).resize((size, size), Image.BICUBIC))
    return out


def measure(page: Path, repeats: int) -> dict[str, float]:
    """Open `page` `repeats` times in one headless Chromium; also time stepping through every step."""
    from liam_hf.viewer.browser import Chromium

    with Chromium() as browser:
        opens, ready = [], []
        for _ in range(repeats):
            opens.append(browser.open(page, ready=READY))
            ready.append(float(browser.evaluate("document.body.dataset.readyMs")) / 1000)
        step_ms = browser.evaluate(
            "(() => { const v = window.liamViewer, n = document.getElementById('slider').max | 0; const t0 = "
            "performance.now(); for (let i = 0; i <= n; i++) v.show(i); return (performance.now() - t0) / (n "
            "+ 1); })()"
        )
    return {
        "open_s_first": round(opens[0], 3),
        "open_s_min": round(min(opens), 3),
        "open_s_median": round(statistics.median(opens), 3),
        "open_s_max": round(max(opens), 3),
        "page_ready_s_median": round(statistics.median(ready), 3),
        "ms_per_step_shown": round(step_ms, 2),
    }


def markdown_table(results: dict) -> str:
    """The results as the Markdown table docs/viewer.md shows."""
    lines = [
        "| page (235 steps) | size MB | open s: median | min | max | first | page's own clock, median s | ms "
        "per step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results["pages"].items():
        lines.append(
            f"| {name} | {r['page_mb']:.2f} | {r['open_s_median']:.2f} | {r['open_s_min']:.2f} | "
            f"{r['open_s_max']:.2f} | {r['open_s_first']:.2f} | {r['page_ready_s_median']:.2f} | "
            f"{r['ms_per_step_shown']:.1f} |"
        )
    lines.append(
        f"\n{results['cpu']}, {results['chromium']}, 1-minute load average "
        f"{results['load_average_1min_at_start']} at the start (2 vCPUs shared with other jobs)."
    )
    return "\n".join(lines)


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(
            line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")
        )
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def _chromium_version() -> str:
    from liam_hf.viewer.browser import find_chromium

    exe = find_chromium()
    return (
        subprocess.run([exe, "--version"], check=False, capture_output=True, text=True).stdout.strip()
        if exe
        else "none"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--alfred", default="/work/shared/alfred", help="real ALFRED folder (json_2.1.0, layouts)"
    )
    parser.add_argument(
        "--trial", default=None, help="trial folder to use instead of the longest train trial"
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument("--table", default=None, help="only print the Markdown table of this results JSON")
    args = parser.parse_args(argv)
    if args.table:
        print(markdown_table(json.loads(Path(args.table).read_text(encoding="utf-8"))))
        return 0

    from liam_hf.viewer import dataset_episodes, write_views

    alfred = Path(args.alfred)
    if args.trial:
        trial, steps = Path(args.trial), None
    else:
        trial, steps = longest_trial(alfred / "json_2.1.0")
    results: dict[str, object] = {
        "cpu": _cpu(),
        "chromium": _chromium_version(),
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),  # the machine is shared
        "trial": str(trial.relative_to(alfred / "json_2.1.0")),
        "map_object_classes": list(OBJECT_CLASSES),
        "pages": {},
    }
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        root = single_trial_root(alfred, trial, tmp / "one")
        (ep,) = dataset_episodes(str(root), ["train"], max_episodes=1, object_classes=OBJECT_CLASSES)
        assert steps is None or ep.num_steps == steps, (ep.num_steps, steps)
        results["steps"] = ep.num_steps
        variants = {
            "annotations only (no frames)": [],
            "synthetic frames 300 px": synthetic_frames(tmp, ep.num_steps),
            "photo crops 300 px": photo_frames(ep.num_steps),
        }
        for name, frames in variants.items():
            ep.frames = frames
            out = tmp / name.split()[0]
            start = time.perf_counter()
            write_views([ep], out)
            write_s = time.perf_counter() - start
            page = out / f"{ep.key}.html"
            row = {"page_mb": round(page.stat().st_size / 1e6, 3), "write_s": round(write_s, 2)}
            row.update(measure(page, args.repeats))
            results["pages"][name] = row
            print(f"{name:32s} {row}", flush=True)
    print(f"CPU: {results['cpu']}; {results['chromium']}; {results['steps']} steps ({results['trial']})")
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    print(markdown_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
