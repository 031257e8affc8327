"""The CLIP feature cache's pipeline against bare `encode_image` on ready tensors, in one run.

The pipeline is `build_feature_cache` as training runs it: read rows, decode the 300 x 300 PNG frames and
preprocess them (in a background thread, one trial ahead of the image tower), the CLIP image tower
(ViT-B-32 config, random weights, fp32), the instruction's word features from the text cache (built once
before, as `liam train` builds it before the feature cache), write the Arrow cache. The backbone's fingerprint
(a hash of the weights, once per cache) is computed before too, as `liam train` computes it to name the cache
folder and hands it to the build. Every run starts with an
empty in-memory frame cache, as a fresh process does. The reference encodes the same number of
already-preprocessed frames with `get_image_features` at the same batch size. `efficiency` is the
pipeline's frames per second over the reference's.

Beside it, decoding and preprocessing every frame on the calling thread against `decode_and_preprocess`
(chunks on every core; the frame cache's path for a miss), same frames, interleaved: `decode_speedup`.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

from benchmarks.common import interleaved

BATCH = 32


def _synthetic_rows(folder: Path, trials: int) -> Any:
    import datasets

    from liam_hf.data.alfred import load_alfred
    from liam_hf.synthetic import generate_synthetic_alfred

    generate_synthetic_alfred(folder, num_train=trials, num_valid=0, seed=0, num_floor_plans=2)
    rows = load_alfred(str(folder), "train", annotations="first")
    return rows.cast_column("frames", datasets.List(datasets.Image(decode=False)))


def measure(trials: int, repeats: int) -> dict[str, Any]:
    """Frames per second of both ways and their ratio."""
    from liam_hf.processing.processing_liam import LiamProcessor

    from benchmarks.train_step import full_size_model
    from liam_hf.data.feature_cache import build_feature_cache
    from liam_hf.data.frames import PIXELS
    from liam_hf.data.text_cache import text_lookup_for

    model = full_size_model().eval()
    processor = LiamProcessor.from_config(model.config)
    work = Path(tempfile.mkdtemp(prefix="liam-bench-features-"))
    try:
        rows = _synthetic_rows(work / "data", trials)
        frames = sum(len(r["frames"]) for r in rows)
        size = model.config.image_size
        pixels = torch.randn(frames, 3, size, size)
        text = text_lookup_for(rows, model, processor, model.config.language_granularity, root=work / "text")
        fingerprint = model.clip_fingerprint(processor)

        def pipeline() -> None:
            PIXELS.clear()
            build_feature_cache(
                rows,
                model,
                processor,
                work / "cache",
                batch_size=BATCH,
                overwrite=True,
                text_lookup=text,
                fingerprint=fingerprint,
            )

        @torch.no_grad()
        def bare() -> None:
            for i in range(0, frames, BATCH):
                model.get_image_features(pixels[i : i + BATCH])

        t = interleaved({"pipeline": pipeline, "bare": bare}, repeats, warmup=0)
        decoding = _decode_speedup(processor, [f for r in rows for f in r["frames"]], repeats)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "efficiency": t["bare"] / t["pipeline"],
        "frames": frames,
        "rows": len(rows),
        "pipeline_frames_per_s": frames / t["pipeline"],
        "bare_encode_image_frames_per_s": frames / t["bare"],
        "batch_size": BATCH,
        **decoding,
    }


def _decode_speedup(processor: Any, frames: list[Any], repeats: int) -> dict[str, Any]:
    """Frames per second decoded + preprocessed on one thread and on every core, and whether they agree."""
    from liam_hf.data.frames import decode_and_preprocess, decode_frame

    def one_thread() -> torch.Tensor:
        return processor.preprocess_images([decode_frame(f) for f in frames])

    def all_cores() -> torch.Tensor:
        return decode_and_preprocess(processor, frames)

    t = interleaved({"one_thread": one_thread, "all_cores": all_cores}, repeats)
    return {
        "decode_one_thread_frames_per_s": len(frames) / t["one_thread"],
        "decode_all_cores_frames_per_s": len(frames) / t["all_cores"],
        "decode_speedup": t["one_thread"] / t["all_cores"],
        "decode_outputs_equal": bool(torch.equal(one_thread(), all_cores())),
    }
