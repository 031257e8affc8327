"""Parquet build + streaming (docs/design.md 4.3).

Round trip, node split, DataLoader workers, atomic builds.
"""

from __future__ import annotations

import importlib.util
import io
import json
import sys
from pathlib import Path

import datasets
import numpy as np
import pytest
from conftest import Terminal
from test_data_alfred import DEFAULT_LOWS, write_layouts, write_trial

from liam_hf.data.alfred import FEATURES, AlfredFormatError, load_alfred
from liam_hf.data.parquet import build_alfred_parquet, split_by_node

ROOT = Path(__file__).resolve().parents[1]
NUM_TRIALS = 8


def _script():
    spec = importlib.util.spec_from_file_location(
        "build_alfred", ROOT / "datasets_scripts" / "build_alfred.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("raw")
    write_layouts(root)
    for i in range(NUM_TRIALS):
        lows = DEFAULT_LOWS[: 2 + i % 5]
        write_trial(
            root,
            task=f"pick_and_place_simple-Apple-None-Sink-{i % 3}",
            trial=f"trial_T2019_{i:03d}",
            lows=lows,
            num_anns=1 + i % 3,
            frames=True,
        )
    write_trial(root, split="tests_seen", trial="trial_T2019_900", plan=False)
    return root


@pytest.fixture(scope="module")
def built(raw: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("built") / "alfred-parquet"
    rc = _script().main(
        [
            "--alfred-root",
            str(raw),
            "--out",
            str(out),
            "--splits",
            "valid_seen",
            "tests_seen",
            "--num-shards",
            "4",
        ]
    )
    assert rc == 0
    return out


def _key(row: dict) -> tuple:
    return (row["trial"], row["annotation_index"])


def _comparable(row: dict) -> dict:
    out = {k: v for k, v in row.items() if k != "frames"}
    out["frames"] = [np.asarray(im).tolist() for im in row["frames"]]
    return out


def test_layout_card_and_features(raw: Path, built: Path, tmp_path: Path) -> None:
    files = sorted(p.name for p in (built / "data").iterdir())
    assert [f for f in files if f.startswith("valid")] == [
        f"valid_seen-0000{i}-of-00004.parquet" for i in range(4)
    ]
    assert "tests_seen-00000-of-00001.parquet" in files  # 1 trial: 1 shard
    card = (built / "README.md").read_text()
    assert "configs:" in card and "path: data/valid_seen-*.parquet" in card
    assert "`ClassLabel` ids" in card and 'features["actions"].feature.names' in card
    for published in (
        card,
        (built / "build_report.json").read_text(),
    ):  # both go to the Hub with --push-to-hub
        assert str(raw) not in published and str(raw.parent) not in published, (
            "a local path would be published"
        )
    assert not list(built.parent.glob(".*tmp*"))
    ds = datasets.load_dataset(str(built), split="valid_seen", cache_dir=str(tmp_path))  # found by the card
    assert ds.features == FEATURES
    assert isinstance(ds.features["frames"].feature, datasets.Image)
    report = json.loads((built / "build_report.json").read_text())
    assert report["splits"]["valid_seen"]["rows"] == len(ds) == sum(1 + i % 3 for i in range(NUM_TRIALS))


def test_build_draws_a_progress_bar_on_a_terminal_only(raw: Path, tmp_path: Path, monkeypatch) -> None:
    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        monkeypatch.setattr(sys, "stderr", stream)
        argv = ["--alfred-root", str(raw), "--out", str(tmp_path / f"out-{drawn}"), "--splits", "valid_seen"]
        assert _script().main([*argv, "--num-shards", "2"]) == 0
        assert ("valid_seen shards: 100%" in stream.getvalue() and "2/2" in stream.getvalue()) is drawn, drawn


def test_streaming_shards_equal_raw_reader_in_order(raw: Path, built: Path, tmp_path: Path) -> None:
    reference = [_comparable(r) for r in load_alfred(raw, "valid_seen", cache_dir=str(tmp_path / "c"))]
    stream = load_alfred(built, "valid_seen", streaming=True)
    assert isinstance(stream, datasets.IterableDataset) and stream.num_shards == 4
    streamed = [_comparable(r) for r in stream]
    assert streamed == reference
    assert all(len(r["frames"]) == len(r["actions"]) for r in streamed)
    first = list(load_alfred(built, "valid_seen", streaming=True, annotations="first"))
    assert len(first) == NUM_TRIALS
    tests = load_alfred(built, "tests_seen")
    assert len(tests) == 2 and tests[0]["actions"] == []


def test_split_by_node_gives_disjoint_halves(built: Path) -> None:
    whole = [_key(r) for r in load_alfred(built, "valid_seen", streaming=True)]
    halves = [
        [_key(r) for r in split_by_node(load_alfred(built, "valid_seen", streaming=True), rank, 2)]
        for rank in range(2)
    ]
    assert halves[0] and halves[1]
    assert not set(halves[0]) & set(halves[1])
    assert sorted(halves[0] + halves[1]) == sorted(whole) and len(halves[0] + halves[1]) == len(whole)
    with pytest.raises(ValueError, match="divide evenly"):
        split_by_node(load_alfred(built, "valid_seen", streaming=True), 0, 3)


def test_dataloader_two_workers_read_distinct_shards_every_row_once(built: Path) -> None:
    import torch
    from torch.utils.data import DataLoader

    def tag(row: dict) -> dict:
        info = torch.utils.data.get_worker_info()
        return {"worker": -1 if info is None else info.id}

    stream = (
        load_alfred(built, "valid_seen", streaming=True)
        .select_columns(["trial", "annotation_index"])
        .map(tag)
    )
    rows = list(DataLoader(stream, batch_size=None, num_workers=2, collate_fn=lambda r: r))
    whole = [_key(r) for r in load_alfred(built, "valid_seen", streaming=True)]
    assert sorted(_key(r) for r in rows) == sorted(whole) and len(rows) == len(whole)
    by_worker = {w: {r["trial"] for r in rows if r["worker"] == w} for w in (0, 1)}
    assert by_worker[0] and by_worker[1] and not by_worker[0] & by_worker[1]
    # each worker reads whole shards: the trials of a shard all come from one worker
    shard_of = {}
    for i in range(4):
        part = datasets.load_dataset(
            "parquet", data_files=str(built / f"data/valid_seen-0000{i}-of-00004.parquet"), split="train"
        )
        shard_of.update({t: i for t in part["trial"]})
    for w in (0, 1):
        assert {shard_of[t] for t in by_worker[w]}.isdisjoint({shard_of[t] for t in by_worker[1 - w]})


def test_failed_build_leaves_nothing_that_looks_complete(raw: Path, tmp_path: Path) -> None:
    bad_root = tmp_path / "raw"
    write_layouts(bad_root)
    write_trial(bad_root, trial="trial_T2019_000")
    bad = write_trial(bad_root, trial="trial_T2019_001")
    (bad / "traj_data.json").write_text('{"scene": {')
    out = tmp_path / "out"
    with pytest.raises(AlfredFormatError, match="traj_data.json"):
        build_alfred_parquet(bad_root, out, ["valid_seen"], num_shards=2)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    rc = _script().main(
        [
            "--alfred-root",
            str(bad_root),
            "--out",
            str(out),
            "--splits",
            "valid_seen",
            "--skip-invalid",
            "--num-shards",
            "2",
        ]
    )
    assert rc == 0
    report = json.loads((out / "build_report.json").read_text())
    assert report["splits"]["valid_seen"]["rows"] == 2
    relative = (bad / "traj_data.json").relative_to(bad_root / "json_2.1.0").as_posix()
    assert len(report["skipped"]) == 1 and report["skipped"][0]["file"] == relative
    assert str(bad_root) not in (out / "build_report.json").read_text()  # published: no local path
    with pytest.raises(FileExistsError):
        build_alfred_parquet(bad_root, out, ["valid_seen"])


def test_push_to_hub_uploads_the_build(raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import huggingface_hub

    calls = []

    class FakeApi:
        def __init__(self, token=None) -> None:
            pass

        def create_repo(self, repo_id, **kw):
            calls.append(("create", repo_id, kw["repo_type"]))

        def upload_folder(self, folder_path, repo_id, **kw):
            calls.append(("upload", repo_id, sorted(p.name for p in Path(folder_path).iterdir())))
            return "https://hub/commit"

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    build_alfred_parquet(raw, tmp_path / "o", ["valid_seen"], num_shards=2, push_to_hub="me/alfred")
    assert calls == [
        ("create", "me/alfred", "dataset"),
        ("upload", "me/alfred", ["README.md", "build_report.json", "data"]),
    ]


@pytest.mark.skipif(not Path("/work/shared/alfred/json_2.1.0").is_dir(), reason="real ALFRED not present")
def test_real_valid_round_trip(tmp_path: Path) -> None:
    out = tmp_path / "pq"
    build_alfred_parquet("/work/shared/alfred", out, ["valid_unseen"], num_shards=4)
    raw = load_alfred("/work/shared/alfred", "valid_unseen")
    stream = load_alfred(out, "valid_unseen", streaming=True)
    for a, b in zip(raw, stream, strict=True):
        assert a == b
