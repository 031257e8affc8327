"""The synthetic painter's near-plane clipping in plain Python floats, against numpy before, one run.

A polygon that crosses the camera's near plane (the floor tiles and walls beside the agent, about 15 a
frame) is clipped, projected and bounds-checked. Before this change that ran as numpy operations on three
to six points, where each call costs more than its arithmetic; now it runs on lists of floats, the same IEEE
operations in the same order. Timed interleaved in one process: the generator on one process writing the
same trials with each painter; the sha256 tree digests of every output (PNG bytes included), taken after
the timing, must all be equal.

    python -m benchmarks.near_plane_clip [--trials 48] [--repeats 3] [--json FILE]
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import benchmark_main, cpu_description, interleaved
from liam_hf.synthetic import generate_synthetic_alfred, painter, tree_digest
from liam_hf.synthetic.painter import NEAR, Color, Painter


def _numpy_clip_near(poly: np.ndarray) -> np.ndarray:
    """The clip before this change: Sutherland-Hodgman on numpy rows."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class NumpyClipPainter(Painter):
    """`Painter` before this change: `polygon_cam` in numpy."""

    def polygon_cam(self, cam: np.ndarray, px: np.ndarray, color: Color) -> None:
        front = cam[:, 2] >= NEAR
        if not front.any():
            return
        if not front.all():
            cam = _numpy_clip_near(cam)
            if len(cam) < 3:
                return
            px = self.camera.project(cam)
        s = self.camera.size
        lo, hi = px.min(axis=0), px.max(axis=0)
        if hi[0] < 0 or hi[1] < 0 or lo[0] >= s or lo[1] >= s:
            return
        if (np.abs(px) > 1e5).any():
            px = np.clip(px, -1e5, 1e5)
        self._fill(px.ravel().tolist(), color)


def measure(trials: int, repeats: int) -> dict[str, Any]:
    """Seconds to generate `trials` train trials on one process with each painter, and their digests."""
    work = Path(tempfile.mkdtemp(prefix="liam-bench-clip-"))
    painters = {"numpy": NumpyClipPainter, "python": Painter}
    outputs: dict[str, list[Path]] = {name: [] for name in painters}

    def generate(name: str) -> None:  # into a fresh folder: the digests are taken after the timing
        out = work / f"{name}-{len(outputs[name])}"
        outputs[name].append(out)
        painter.Painter = painters[name]  # what render_frame draws with
        try:
            generate_synthetic_alfred(out, num_train=trials, num_valid=4, num_floor_plans=12, workers=1)
        finally:
            painter.Painter = Painter

    try:
        seconds = interleaved({name: lambda n=name: generate(n) for name in painters}, repeats)
        digests = {tree_digest(out) for runs in outputs.values() for out in runs}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "trials": trials,
        "seconds": {name: round(s, 3) for name, s in seconds.items()},
        "speedup": round(seconds["numpy"] / seconds["python"], 2),
        "same_bytes": len(digests) == 1,
        "cpu": cpu_description(),
    }


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, trials=48, repeats=3)


if __name__ == "__main__":
    raise SystemExit(main())
