"""Rows as training and evaluation read them: `max_episodes` reads only the rows asked for."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from liam_hf.processing.processing_liam import LiamProcessor
from test_data_alfred import write_layouts, write_trial

from liam_hf.data.alfred import load_alfred
from liam_hf.data.collators import EpisodeCollator, pair_index
from liam_hf.data.labels import action_names
from liam_hf.data.maps import semantic_maps
from liam_hf.data.rows import load_rows


def _trials(root: Path, n: int) -> list[Path]:
    write_layouts(root)
    return [write_trial(root, trial=f"trial_T2019_{i:03d}", num_anns=2) for i in range(n)]


def test_max_episodes_reads_only_the_rows_asked_for(tmp_path: Path) -> None:
    """A broken trial after the first rows is never read (the whole split is not built)."""
    _trials(tmp_path / "good", 3)
    full = load_rows(tmp_path / "good", "valid_seen")
    first = load_rows(tmp_path / "good", "valid_seen", max_episodes=3)
    assert len(full) == 6 and len(first) == 3
    assert first.to_list() == full.select(range(3)).to_list()  # the first rows of the split, same content

    _trials(tmp_path / "broken", 3)
    last = max((tmp_path / "broken").rglob("traj_data.json"))
    last.write_text("{ not json")
    rows = load_rows(tmp_path / "broken", "valid_seen", max_episodes=2)
    assert len(rows) == 2 and rows[0]["task_id"] == full[0]["task_id"]


def test_max_episodes_beyond_the_split_gives_the_whole_split(tmp_path: Path) -> None:
    _trials(tmp_path, 2)
    assert len(load_rows(tmp_path, "valid_seen", max_episodes=50)) == 4


def test_actions_are_class_label_ids_read_back_as_names(tmp_path: Path) -> None:
    """`load_alfred` stores ClassLabel ids, `load_rows` reads names; maps and collators take both."""
    _trials(tmp_path, 2)
    ids = load_alfred(tmp_path, "valid_seen")
    labels = ids.features["actions"].feature
    names = load_rows(tmp_path, "valid_seen")
    assert list(names["actions"]) == [labels.int2str(a) for a in ids["actions"]]
    assert list(pickle.loads(pickle.dumps(names))["actions"]) == list(names["actions"])  # spawned workers
    assert [r["actions"] for r in load_rows(tmp_path, "valid_seen", streaming=True)] == list(names["actions"])
    np.testing.assert_array_equal(semantic_maps(ids[0]), semantic_maps(names[0]))
    collate = EpisodeCollator(LiamProcessor(image_size=32), use_images=False, use_map=True)
    by_id, by_name = collate([ids[0], ids[1]]), collate([names[0], names[1]])
    assert by_id.keys() == by_name.keys() and all(torch.equal(by_id[k], by_name[k]) for k in by_id)
    counts = {"num_frames": [99] * len(ids)}
    assert pair_index({"actions": list(ids["actions"]), **counts}) == pair_index({**names[:], **counts})
    with pytest.raises(ValueError, match="neither an action name nor a label id 0 .. 12"):
        action_names([13])
