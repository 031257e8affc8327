"""Text features keyed by the token row.

Equal to the text tower, shared by runs, never stale, and training with them equals training without them on
real ALFRED annotations.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.processing.processing_liam import LiamProcessor
from safetensors.torch import load_file
from training_utils import REAL_ALFRED, read_log, tiny_train_config

from liam_hf.data.text_cache import (
    CACHE_ENV,
    TextCacheMismatchError,
    TextFeatureStore,
    TextLookup,
    encode_missing,
    text_lookup_for,
)

needs_real = pytest.mark.skipif(
    not (REAL_ALFRED / "json_2.1.0").is_dir(), reason="real ALFRED annotations not available"
)


@pytest.fixture(scope="module")
def model() -> LiamForActionPrediction:
    torch.manual_seed(0)
    return LiamForActionPrediction(tiny_liam_config(use_images=False)).eval()


@pytest.fixture(scope="module")
def processor(model) -> LiamProcessor:
    return LiamProcessor.from_config(model.config)


ROWS = [
    {
        "goal": "Put a washed apple in the fridge.",
        "instructions": ["Turn left, walk to the sink.", "Wash it!"],
    },
    {"goal": "Slice the bread", "instructions": ["Pick up the knife on the counter top."]},
]


def test_trimmed_batch_equals_the_full_length_tower(model, processor) -> None:
    ids = processor.tokenize_instruction(
        ROWS[0]["goal"].split() + ["a much longer sentence with words"], "word"
    )
    with torch.no_grad():
        full, trimmed = model.get_text_features(ids), model.get_text_features_trimmed(ids)
    assert (ids != 0).sum(1).max() < 12  # the batch really is cut (77 -> its longest row)
    torch.testing.assert_close(trimmed, full, rtol=0, atol=1e-5)


@pytest.mark.parametrize("granularity", ["word", "sentence"])
def test_lookup_equals_running_the_text_tower(model, processor, tmp_path: Path, granularity: str) -> None:
    lookup = text_lookup_for(ROWS, model, processor, granularity, root=tmp_path)
    for row in ROWS:
        ids = processor.tokenize_instruction([row["goal"], *row["instructions"]], granularity)
        with torch.no_grad():
            want = model.get_text_features(ids).numpy()
        np.testing.assert_allclose(lookup.text(row), want, rtol=0, atol=1e-5)
    batch = lookup.batch(ROWS)
    assert batch["text_attention_mask"].sum(1).tolist() == [len(lookup.text(r)) for r in ROWS]


def test_units_are_encoded_once_and_shared_by_later_runs(model, processor, tmp_path: Path) -> None:
    first = text_lookup_for(ROWS, model, processor, "word", root=tmp_path)
    n = len(first.store)
    assert n == len({w for r in ROWS for w in processor.split_instruction([r["goal"], *r["instructions"]])})

    class Counting:  # the same backbone, counting the rows it is asked to encode
        def __init__(self) -> None:
            self.rows = 0

        def clip_fingerprint(self, processor=None) -> str:
            return model.clip_fingerprint(processor)

        def get_text_features(self, ids: torch.Tensor) -> torch.Tensor:
            self.rows += len(ids)
            return model.get_text_features(ids)

    enc = Counting()
    more = [*ROWS, {"goal": "Slice the apple", "instructions": ["Open the fridge"]}]
    second = text_lookup_for(more, enc, processor, "word", root=tmp_path)
    assert enc.rows == 1 and len(second.store) == n + 1  # only "open" was new
    np.testing.assert_array_equal(second.text(ROWS[0]), first.text(ROWS[0]))


def test_other_backbone_gets_its_own_folder_and_a_foreign_folder_is_refused(model, processor, tmp_path):
    torch.manual_seed(1)
    other = LiamForActionPrediction(tiny_liam_config(use_images=False)).eval()
    a = text_lookup_for(ROWS, model, processor, "word", root=tmp_path)
    b = text_lookup_for(ROWS, other, processor, "word", root=tmp_path)
    assert a.store.path != b.store.path
    assert not np.allclose(a.text(ROWS[0]), b.text(ROWS[0]))
    with pytest.raises(TextCacheMismatchError, match="fingerprint"):
        TextFeatureStore(a.store.path, other.clip_fingerprint(processor), 77)


def test_a_half_written_shard_is_never_read(model, processor, tmp_path: Path) -> None:
    store = TextFeatureStore.for_encoder(model, processor, tmp_path)
    (store.path / ".shard-00000-deadbeef.safetensors.tmp").write_bytes(b"partial")
    ids = processor.tokenize_units(["apple", "fridge"]).numpy()
    assert encode_missing(store, ids, model) == 2
    reopened = TextFeatureStore.for_encoder(model, processor, tmp_path)
    assert len(reopened) == 2
    np.testing.assert_array_equal(reopened.lookup(ids), store.lookup(ids))
    with pytest.raises(KeyError, match="no feature"):
        TextLookup(reopened, processor, "word").text({"goal": "banana", "instructions": []})


@needs_real
def test_training_with_the_text_cache_equals_training_without_it(tmp_path: Path, monkeypatch) -> None:
    """A few real annotations, no pixels: the cached run's losses and weights equal the on-the-fly run's."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "text_cache"))
    runs = {}
    for mode in ("never", "always"):
        cfg = tiny_train_config(
            REAL_ALFRED,
            tmp_path / mode,
            train_split="valid_seen",
            max_episodes=4,
            max_steps=3,
            batch_size=2,
            mixed_precision="no",
            use_feature_cache=mode,
            model={"use_images": False, "use_map": False, "dropout": 0.0, "adapter_dropout": 0.0},
        )
        from liam_hf.training.trainer import train

        runs[mode] = train(cfg)
    logs = {m: [r["loss"] for r in read_log(out)] for m, out in runs.items()}
    np.testing.assert_allclose(logs["always"], logs["never"], rtol=1e-5)
    a, b = load_file(runs["never"] / "model.safetensors"), load_file(runs["always"] / "model.safetensors")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5)
    (info,) = (tmp_path / "text_cache").rglob("text_cache.json")  # one backbone, one folder
    assert json.loads(info.read_text())["context_length"] == 77
    assert list(info.parent.glob("shard-*.safetensors"))
