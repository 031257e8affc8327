"""Feature cache (docs/design.md 4.4): per-row text / frame embeddings, fingerprint check, atomic save."""

from __future__ import annotations

import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import Terminal
from liam_hf.processing.processing_liam import LiamProcessor
from test_data_alfred import DEFAULT_LOWS, write_layouts, write_trial

from liam_hf.data.alfred import load_alfred
from liam_hf.data.feature_cache import (
    FeatureCacheMismatchError,
    FeatureLookup,
    build_feature_cache,
    load_feature_cache,
    read_cache_info,
)

DIM = 8


class FakeEncoder:
    """The three methods the cache needs (and the token-level one), deterministic, no model code."""

    def __init__(self, seed: int = 0, fail_after: int | None = None) -> None:
        g = torch.Generator().manual_seed(seed)
        self.words = torch.randn(101, DIM, generator=g)
        self.pixels = torch.randn(3, DIM, generator=g)
        self.calls = 0
        self.fail_after = fail_after

    def get_text_features(self, input_ids: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise RuntimeError("encoder failed")
        return self.words[input_ids % 101].mean(1)

    def get_text_token_features(self, input_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.words[input_ids % 101], input_ids != 0

    def get_image_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return pixel_values.mean(dim=(2, 3)) @ self.pixels

    def clip_fingerprint(self, processor=None) -> str:
        return hashlib.sha256(self.words.numpy().tobytes() + self.pixels.numpy().tobytes()).hexdigest()


@pytest.fixture(scope="module")
def processor() -> LiamProcessor:
    return LiamProcessor(image_size=32)


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    write_layouts(root)
    write_trial(root, trial="trial_T2019_000", frames=True, num_anns=2)
    write_trial(root, trial="trial_T2019_001", lows=DEFAULT_LOWS[:3], num_anns=1)  # no pixels
    return load_alfred(root, "valid_seen", cache_dir=str(root / "hf"))


@pytest.mark.parametrize("granularity", ["word", "sentence", "token"])
def test_cache_holds_each_rows_features(rows, processor, tmp_path: Path, granularity: str) -> None:
    enc = FakeEncoder()
    out = build_feature_cache(rows, enc, processor, tmp_path / "cache", granularity=granularity, batch_size=4)
    cache = load_feature_cache(out, enc.clip_fingerprint(), granularity=granularity)
    assert len(cache) == len(rows) == 3
    assert cache["task_id"] == rows["task_id"] and cache["annotation_index"] == rows["annotation_index"]
    lookup = FeatureLookup(cache)
    for row in rows:
        got = lookup(row)
        ids = processor.tokenize_instruction([row["goal"], *row["instructions"]], granularity)
        if granularity == "token":
            feats, valid = enc.get_text_token_features(ids)
            want = feats[valid].numpy()
        else:
            want = enc.get_text_features(ids).numpy()
        if granularity == "sentence":
            assert len(want) == 1 + len(row["instructions"])
        np.testing.assert_allclose(got["text_embeds"], want, rtol=1e-5, atol=1e-6)
        if row["frames"]:
            pix = processor.preprocess_images(row["frames"])
            np.testing.assert_allclose(
                got["image_embeds"], enc.get_image_features(pix).numpy(), rtol=1e-5, atol=1e-6
            )
            assert got["image_embeds"].shape == (len(row["actions"]), DIM)
        else:
            assert got["image_embeds"].shape == (0, DIM)
    info = read_cache_info(out)
    assert info["fingerprint"] == enc.clip_fingerprint() and info["granularity"] == granularity
    assert info["processor"]["image_size"] == 32


def test_build_draws_a_progress_bar_on_a_terminal_only(rows, processor, tmp_path: Path, monkeypatch) -> None:
    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        monkeypatch.setattr(sys, "stderr", stream)
        build_feature_cache(rows, FakeEncoder(), processor, tmp_path / f"cache-{drawn}", batch_size=4)
        assert ("feature cache: 100%" in stream.getvalue() and "3/3" in stream.getvalue()) is drawn, drawn


def test_lookup_batch_pads_text_and_cuts_frames(rows, processor, tmp_path: Path) -> None:
    enc = FakeEncoder()
    lookup = FeatureLookup(
        load_feature_cache(build_feature_cache(rows, enc, processor, tmp_path / "c"), enc.clip_fingerprint())
    )
    with_frames = [r for r in rows if r["frames"]]
    batch = lookup.batch(with_frames, [3, 5])
    assert batch["image_embeds"].shape == (2, 5, DIM) and batch["image_embeds"][0, 3:].abs().sum() == 0
    m = [len(lookup(r)["text_embeds"]) for r in with_frames]
    assert batch["text_embeds"].shape == (2, max(m), DIM)
    assert batch["text_attention_mask"].sum(1).tolist() == m
    with pytest.raises(ValueError, match="frame embeddings"):
        lookup.batch(list(rows), [2, 2, 2])


def test_other_backbone_is_refused_naming_both(rows, processor, tmp_path: Path) -> None:
    enc, other = FakeEncoder(0), FakeEncoder(1)
    out = build_feature_cache(rows, enc, processor, tmp_path / "cache")
    with pytest.raises(FeatureCacheMismatchError) as err:
        load_feature_cache(out, other.clip_fingerprint())
    assert enc.clip_fingerprint() in str(err.value) and other.clip_fingerprint() in str(err.value)
    with pytest.raises(FeatureCacheMismatchError, match="sentence"):
        load_feature_cache(out, enc.clip_fingerprint(), granularity="sentence")
    with pytest.raises(FileExistsError):
        build_feature_cache(rows, enc, processor, out)


def test_failed_build_leaves_nothing(rows, processor, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    with pytest.raises(RuntimeError, match="encoder failed"):
        build_feature_cache(rows, FakeEncoder(fail_after=2), processor, out)
    assert list(tmp_path.iterdir()) == []


def test_undecoded_frames_give_the_same_features(rows, processor, tmp_path: Path) -> None:
    import datasets

    enc = FakeEncoder()
    undecoded = rows.cast_column("frames", datasets.List(datasets.Image(decode=False)))
    a = FeatureLookup(
        load_feature_cache(build_feature_cache(rows, enc, processor, tmp_path / "a"), enc.clip_fingerprint())
    )
    b = FeatureLookup(
        load_feature_cache(
            build_feature_cache(undecoded, enc, processor, tmp_path / "b"), enc.clip_fingerprint()
        )
    )
    np.testing.assert_array_equal(a(rows[0])["image_embeds"], b(rows[0])["image_embeds"])


def test_streaming_rows_and_overwrite(rows, processor, tmp_path: Path) -> None:
    enc = FakeEncoder()
    out = build_feature_cache(rows.to_iterable_dataset(num_shards=1), enc, processor, tmp_path / "c")
    assert json.loads((out / "feature_cache.json").read_text())["num_rows"] == 3
    build_feature_cache(rows.select([0]), enc, processor, out, overwrite=True)
    assert len(load_feature_cache(out, enc.clip_fingerprint())) == 1


def test_data_code_does_not_import_model_code() -> None:
    """The data modules import no model code (the package __init__ aside): the encoder is duck-typed."""
    import ast

    import liam_hf.data.feature_cache as fc

    for name in ("feature_cache.py", "alfred.py", "maps.py", "parquet.py"):
        tree = ast.parse((Path(fc.__file__).parent / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert "modeling" not in (node.module or ""), (name, node.module)
            elif isinstance(node, ast.Import):
                assert not any("modeling" in a.name for a in node.names), name


def test_with_a_tiny_liam_backbone(rows, tmp_path: Path, tiny_clip_config: dict) -> None:
    """A real (tiny, random) LIAM backbone through the duck-typed interface; another seed is refused."""
    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    config = LiamConfig(
        clip_model_name="tiny",
        clip_model_config=tiny_clip_config,
        hidden_size=32,
        num_attention_heads=4,
        intermediate_size=64,
        language_granularity="sentence",
    )
    torch.manual_seed(0)
    model = LiamForActionPrediction(config).eval()
    proc = LiamProcessor.from_config(config)
    out = build_feature_cache(rows, model, proc, tmp_path / "cache", batch_size=8)
    got = FeatureLookup(load_feature_cache(out, model.clip_fingerprint(proc), granularity="sentence"))(
        rows[0]
    )
    with torch.no_grad():
        ids = proc.tokenize_instruction([rows[0]["goal"], *rows[0]["instructions"]], "sentence")
        np.testing.assert_allclose(got["text_embeds"], model.get_text_features(ids).numpy(), atol=1e-5)
        pix = proc.preprocess_images(rows[0]["frames"])
        np.testing.assert_allclose(got["image_embeds"], model.get_image_features(pix).numpy(), atol=1e-5)
    torch.manual_seed(1)
    other = LiamForActionPrediction(config)
    with pytest.raises(FeatureCacheMismatchError, match=other.clip_fingerprint(proc)):
        load_feature_cache(out, other.clip_fingerprint(proc))


def _replace_content(root: Path, split: str = "train") -> None:
    """Every instruction replaced and every frame blacked out, the trial and annotation keys kept."""
    from PIL import Image

    for traj in sorted((root / "json_2.1.0" / split).rglob("traj_data.json")):
        data = json.loads(traj.read_text())
        for ann in data["turk_annotations"]["anns"]:
            ann["task_desc"] = "Walk around the room and stop."
            ann["high_descs"] = ["Turn around twice." for _ in ann["high_descs"]]
        traj.write_text(json.dumps(data))
        for frame in (traj.parent / "raw_images").glob("*"):
            with Image.open(frame) as im:
                black = Image.new(im.mode, im.size)
            black.save(frame, format=im.format)


@pytest.mark.parametrize("granularity", ["word", "token"])
def test_retrain_after_editing_instructions_and_frames_never_reuses_old_features(
    tmp_path_factory, tmp_path: Path, granularity: str
) -> None:
    """Issue 14 item 3: same row keys, new content, same output folder, use_feature_cache auto.

    The cache is rebuilt (the losses are those of a run that computes the features of the new data on the
    fly).
    """
    import shutil

    from training_utils import read_log, synthetic_root, tiny_train_config

    from liam_hf.training.trainer import train

    data = tmp_path / "alfred"
    shutil.copytree(synthetic_root(tmp_path_factory), data)

    def run(out: Path, mode: str) -> list[float]:
        cfg = tiny_train_config(
            data,
            out,
            max_episodes=12,
            max_steps=6,  # two passes over 12 train rows: "auto" builds the cache
            mixed_precision="no",
            use_feature_cache=mode,
            model={"language_granularity": granularity},
            overwrite=True,  # retrain into the same folder; --overwrite keeps its feature_cache/
        )
        train(cfg)
        return [r["loss"] for r in read_log(out)]

    old = run(tmp_path / "run", "auto")
    assert list((tmp_path / "run" / "feature_cache").iterdir()), "the first run built a cache"
    _replace_content(data)
    again = run(tmp_path / "run", "auto")
    fresh = run(tmp_path / "fresh", "never")
    assert not np.allclose(again, old, rtol=1e-4)
    np.testing.assert_allclose(again, fresh, rtol=1e-4)


def test_frames_are_prepared_in_a_background_thread_with_equal_features(
    rows, processor, tmp_path: Path, monkeypatch
) -> None:
    import threading

    from liam_hf.data import feature_cache

    threads = []
    prepare = feature_cache._prepare_frames

    def recording(processor, frames):
        threads.append(threading.current_thread().name)
        return prepare(processor, frames)

    monkeypatch.setattr(feature_cache, "_prepare_frames", recording)
    enc = FakeEncoder()
    lookup = FeatureLookup(
        load_feature_cache(build_feature_cache(rows, enc, processor, tmp_path / "c"), enc.clip_fingerprint())
    )
    assert len(threads) == 2 and all(name.startswith("liam-feature-frames") for name in threads)
    row = next(r for r in rows if r["frames"])
    want = enc.get_image_features(processor.preprocess_images(row["frames"])).numpy()
    np.testing.assert_allclose(lookup(row)["image_embeds"], want, rtol=1e-5, atol=1e-6)


def test_an_undecodable_frame_fails_the_build_with_its_own_error(rows, processor, tmp_path: Path) -> None:
    import datasets
    from PIL import UnidentifiedImageError

    undecoded = rows.cast_column("frames", datasets.List(datasets.Image(decode=False)))

    def corrupt_frames(row: dict) -> dict:
        if row["frames"]:
            row["frames"] = [{"bytes": b"not a png", "path": None}] * len(row["frames"])
        return row

    bad = undecoded.map(corrupt_frames, cache_file_name=str(tmp_path.parent / "bad.arrow"))
    with pytest.raises(UnidentifiedImageError):
        build_feature_cache(bad, FakeEncoder(), processor, tmp_path / "cache")
    assert list(tmp_path.iterdir()) == []


def _cache_rows_of(lengths: list[int], dim: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [
        {
            "task_id": f"t{seed}-{i}",
            "trial": f"trial{seed}-{i}",
            "split": "train",
            "annotation_index": 0,
            "content": "x",
            "text_embeds": rng.random((2 + i % 3, dim), dtype=np.float32),
            "image_embeds": rng.random((n, dim), dtype=np.float32),
        }  # fmt: skip
        for i, n in enumerate(lengths)
    ]


def test_lookup_reads_the_arrow_buffers_as_datasets_formats_them():
    """Rows read from the column buffers equal datasets' numpy rows: chunks, empty rows, a selection."""
    import datasets

    from liam_hf.data.feature_cache import cache_features

    parts = [
        datasets.Dataset.from_list(_cache_rows_of(lengths, 8, seed), features=cache_features(8))
        for seed, lengths in enumerate([[3, 0, 5], [1, 7]])
    ]
    cache = datasets.concatenate_datasets(parts)
    assert cache.data.table.column("image_embeds").num_chunks == 2
    for view in (cache, cache.select([4, 0, 2])):
        lookup, rows = FeatureLookup(view), view.with_format("numpy")
        for i in range(len(view)):
            got = lookup(view[i])
            for name in ("text_embeds", "image_embeds"):
                want = rows[i][name].reshape(-1, 8)
                assert got[name].dtype == np.float32 and np.array_equal(got[name], want), (i, name)
        got["image_embeds"][...] = 0  # the caller's own copy
        last = len(view) - 1
        assert np.array_equal(lookup(view[last])["image_embeds"], rows[last]["image_embeds"].reshape(-1, 8))


def test_coverage_reads_each_shared_frame_file_once(rows, processor, tmp_path: Path, monkeypatch) -> None:
    """A trial's annotation rows share its frame files: the coverage check hashes each file once."""
    import datasets

    from liam_hf.data import feature_cache

    enc = FakeEncoder()
    undecoded = rows.cast_column("frames", datasets.List(datasets.Image(decode=False)))
    cache = build_feature_cache(undecoded, enc, processor, tmp_path / "c")
    lookup = FeatureLookup(load_feature_cache(cache, enc.clip_fingerprint()))
    reads, read = [], feature_cache._frame_bytes
    monkeypatch.setattr(feature_cache, "_frame_bytes", lambda f: reads.append(f["path"]) or read(f))
    assert lookup.uncovered(undecoded) == []
    files = [f["path"] for r in undecoded if r["annotation_index"] == 0 for f in r["frames"]]
    assert len(files) > 0 and sorted(reads) == sorted(files)  # two annotation rows of trial 000, read once


def test_a_training_start_checks_an_existing_cache_once(tmp_path_factory, tmp_path: Path, monkeypatch):
    """With a matching cache in place, training checks its coverage (which hashes every frame) once."""
    from training_utils import synthetic_root, tiny_train_config

    from liam_hf.training.trainer import train

    cfg = tiny_train_config(
        synthetic_root(tmp_path_factory), tmp_path / "run", max_episodes=12, max_steps=6,
        mixed_precision="no", use_feature_cache="auto", overwrite=True,
    )  # fmt: skip
    train(cfg)  # two passes over 12 rows: builds the cache
    checks, check = [], FeatureLookup.uncovered
    monkeypatch.setattr(FeatureLookup, "uncovered", lambda self, rows: checks.append(1) or check(self, rows))
    train(cfg)
    assert len(checks) == 1


def test_frames_of_consecutive_trials_reach_the_tower_in_full_batches(processor, tmp_path: Path) -> None:
    """Per-trial batches left most of them part-empty; each row still gets its own frames' features."""
    from liam_hf.data.frames import pixel_values

    class CountingEncoder(FakeEncoder):
        def get_image_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
            self.batches.append(len(pixel_values))
            return super().get_image_features(pixel_values)

    root = tmp_path / "raw"
    write_layouts(root)
    lengths = {"trial_T2019_100": 5, "trial_T2019_101": 3, "trial_T2019_102": 6}
    for trial, n in lengths.items():
        write_trial(root, trial=trial, frames=True, num_anns=2, lows=(DEFAULT_LOWS * 3)[: n - 1])
    many = load_alfred(root, "valid_seen", cache_dir=str(root / "hf"))
    enc = CountingEncoder()
    enc.batches = []
    out = build_feature_cache(many, enc, processor, tmp_path / "cache", granularity="word", batch_size=4)
    assert enc.batches == [4, 4, 4, 2]  # 14 frames; one batch per trial gave [4, 1, 3, 4, 2]
    lookup = FeatureLookup(load_feature_cache(out, enc.clip_fingerprint(), granularity="word"))
    reference = CountingEncoder()
    reference.batches = []
    for row in many:
        own = reference.get_image_features(pixel_values(processor, list(row["frames"])))
        np.testing.assert_allclose(lookup(row)["image_embeds"], own.numpy(), rtol=1e-6, atol=1e-6)


def test_a_fingerprint_the_caller_computed_is_recorded_without_hashing_the_weights_again(
    rows, processor, tmp_path: Path, monkeypatch
) -> None:
    enc = FakeEncoder(0)
    fingerprint = enc.clip_fingerprint()
    hashed = []
    monkeypatch.setattr(enc, "clip_fingerprint", lambda processor=None: hashed.append(1) or fingerprint)
    out = build_feature_cache(rows, enc, processor, tmp_path / "given", fingerprint=fingerprint)
    assert hashed == [] and read_cache_info(out)["fingerprint"] == fingerprint
    assert len(load_feature_cache(out, fingerprint)) == len(rows)
    build_feature_cache(rows, enc, processor, tmp_path / "hashed")
    assert hashed == [1]
