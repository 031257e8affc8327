"""Tampered or broken data (issue 14, data items).

Every case is an error naming file and field, found before any work starts, or a skipped trial with its reason
under ``skip_invalid``.

Realistic inputs: a few real ALFRED trials (``original_samples``, the untouched format with ``images``)
copied into ``tmp_path`` with small rendered frames, and shards built from them.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import datasets
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from test_parquet import _script

from liam_hf.data.alfred import ACTION_LABELS, FEATURES, AlfredFormatError, SkipReport, load_alfred
from liam_hf.data.maps import semantic_maps
from liam_hf.data.parquet import build_alfred_parquet

REAL = Path("/work/shared/alfred")
ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(
    not (REAL / "original_samples" / "json_2.1.0").is_dir(), reason="real ALFRED annotations not present"
)
SPLIT = "valid_seen"
SECRET = b"top secret: the private key of the lab"


def _build_args(raw: Path, out: Path, *extra: str) -> list[str]:
    return ["--alfred-root", str(raw), "--out", str(out), "--splits", SPLIT, "--num-shards", "2", *extra]


def _jpeg(seed: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (seed % 256, (seed * 7) % 256, 9)).save(buf, format="JPEG")
    return buf.getvalue()


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    """Two real valid_seen trials (original format, with ``images``), 8x8 JPEG frames, their layouts."""
    root = tmp_path / "alfred"
    sources = sorted((REAL / "original_samples/json_2.1.0" / SPLIT).glob("*/*/traj_data.json"))[:2]
    (root / "layouts").mkdir(parents=True)
    for src in sources:
        dst = root / "json_2.1.0" / SPLIT / src.parent.parent.name / src.parent.name
        (dst / "raw_images").mkdir(parents=True)
        data = json.loads(src.read_text())
        (dst / "traj_data.json").write_text(json.dumps(data, separators=(",", ":")))
        for k, image in enumerate(data["images"]):
            (dst / "raw_images" / Path(image["image_name"]).with_suffix(".jpg").name).write_bytes(_jpeg(k))
        for layout in (REAL / "layouts").glob(f"{data['scene']['floor_plan']}-*"):
            shutil.copy(layout, root / "layouts" / layout.name)
    return root


def _trials(root: Path) -> list[Path]:
    return sorted(p.parent for p in (root / "json_2.1.0" / SPLIT).glob("*/*/traj_data.json"))


def _edit(trial: Path, fn) -> Path:
    f = trial / "traj_data.json"
    data = json.loads(f.read_text())
    fn(data)
    f.write_text(json.dumps(data))
    return f


def _load(root: Path, tmp_path: Path, **kw):
    return load_alfred(root, SPLIT, cache_dir=str(tmp_path / f"cache-{len(os.listdir(tmp_path))}"), **kw)


def _assert_error_then_skipped(
    root: Path, tmp_path: Path, file: Path, field: str, match: str | None = None
) -> None:
    """The bad trial is an AlfredFormatError naming file and field; skip_invalid leaves the other trial."""
    with pytest.raises(AlfredFormatError, match=match) as err:
        _load(root, tmp_path)
    assert err.value.file.startswith(str(file.parent)) and err.value.field == field, err.value
    report = tmp_path / "skipped.jsonl"
    ds = _load(root, tmp_path, skip_invalid=True, report_path=report)
    assert len(ds) > 0 and file.parent.name not in set(ds["task_id"])
    skipped = SkipReport.read(report).skipped
    assert [e["field"] for e in skipped] == [field] and skipped[0]["reason"]


# --- item 2: frame names stay inside their trial folder ------------------------------------------------


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink_file", "symlink_dir"])
def test_frame_names_must_stay_inside_the_trial_folder(raw: Path, tmp_path: Path, kind: str) -> None:
    secret = tmp_path / "secret.png"
    secret.write_bytes(SECRET)
    trial = _trials(raw)[1]
    if kind == "dotdot":
        rel = os.path.relpath(secret, trial / "raw_images")
        f = _edit(trial, lambda d: d["images"][0].update(image_name=rel))
        field = "images[0].image_name"
    elif kind == "absolute":
        f = _edit(trial, lambda d: d["images"][0].update(image_name=str(secret)))
        field = "images[0].image_name"
    elif kind == "symlink_file":
        first = trial / "raw_images" / "000000000.jpg"
        first.unlink()
        first.symlink_to(secret)
        f = trial / "traj_data.json"
        field = "images[0].image_name"
    else:
        outside = tmp_path / "outside"
        shutil.copytree(trial / "raw_images", outside)
        shutil.rmtree(trial / "raw_images")
        (trial / "raw_images").symlink_to(outside)
        f = trial / "traj_data.json"
        field = "images[0].image_name"
    _assert_error_then_skipped(raw, tmp_path, f, field, match="inside")


def _all_bytes(folder: Path) -> bytes:
    return b"".join(p.read_bytes() for p in folder.rglob("*") if p.is_file())


def test_build_never_copies_a_file_outside_the_trial(raw: Path, tmp_path: Path) -> None:
    secret = tmp_path / "secret.png"
    secret.write_bytes(SECRET)
    trial = _trials(raw)[1]
    rel = os.path.relpath(secret, trial / "raw_images")
    _edit(trial, lambda d: d["images"][-1].update(image_name=rel))
    out = tmp_path / "pq"
    with pytest.raises(AlfredFormatError, match="inside") as err:
        _script().main(_build_args(raw, out))
    last = len(json.loads((trial / "traj_data.json").read_text())["images"]) - 1
    assert err.value.field == f"images[{last}].image_name"
    assert not out.exists()
    assert _script().main(_build_args(raw, out, "--skip-invalid")) == 0
    assert SECRET not in _all_bytes(out)
    assert json.loads((out / "build_report.json").read_text())["skipped"][0]["field"].endswith("image_name")


def test_floor_plan_cannot_name_a_layout_outside_the_layouts_folder(raw: Path, tmp_path: Path) -> None:
    trial = _trials(raw)[1]
    evil = tmp_path / "evil"
    np.save(tmp_path / "evil-layout.npy", np.zeros((3, 2)))
    rel = os.path.relpath(evil, raw / "layouts")
    f = _edit(trial, lambda d: d["scene"].update(floor_plan=rel))
    _assert_error_then_skipped(raw, tmp_path, f, "scene.floor_plan")


# --- item 4: shards hold the bytes whatever the working directory; the build checks what it wrote ------


def _frame_cells(out: Path) -> list[dict]:
    cells = []
    for shard in sorted((out / "data").glob("*.parquet")):
        for row in pq.read_table(shard, columns=["frames"]).column("frames").to_pylist():
            cells += row
    return cells


def test_build_stores_frame_bytes_whatever_the_working_directory(
    raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    for k in range(40):  # files with the frames' bare names in the working directory
        (cwd / f"{k:09d}.jpg").write_bytes(b"not this")
    monkeypatch.chdir(cwd)
    out = tmp_path / "pq"
    build_alfred_parquet(raw, out, [SPLIT], num_shards=2)
    cells = _frame_cells(out)
    assert cells and all(c["bytes"] for c in cells)
    originals = {p.read_bytes() for t in _trials(raw) for p in (t / "raw_images").iterdir()}
    assert {c["bytes"] for c in cells} <= originals


def test_build_verifies_every_frame_it_wrote(
    raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A writer that loses one frame's bytes (as `datasets` did) makes the build fail, naming the shard."""
    real_write = pq.ParquetWriter.write_table
    done = []

    def lossy(self, table, *args, **kwargs):
        if not done and "frames" in table.column_names:
            frames = table.column("frames").to_pylist()
            for row in frames:
                if row:
                    row[0] = {"bytes": row[0]["bytes"][:-7] + b"garbage", "path": row[0]["path"]}
                    done.append(True)
                    break
            index = table.column_names.index("frames")
            table = table.set_column(
                index, "frames", pa.array(frames, type=table.schema.field("frames").type)
            )
        return real_write(self, table, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetWriter, "write_table", lossy)
    out = tmp_path / "pq"
    with pytest.raises(AlfredFormatError, match="frames") as err:
        build_alfred_parquet(raw, out, [SPLIT], num_shards=2)
    assert err.value.file.endswith(".parquet") and done
    assert not out.exists()


# --- corrupt frames (item 10) ------------------------------------------------------------------------


def test_undecodable_frame_is_an_error_at_load_and_build(raw: Path, tmp_path: Path) -> None:
    trial = _trials(raw)[1]
    (trial / "raw_images" / "000000000.jpg").write_bytes(b"\xff\xd8\xff garbage, not a JPEG")
    _assert_error_then_skipped(raw, tmp_path, trial / "traj_data.json", "images[0].image_name", match="image")
    with pytest.raises(AlfredFormatError, match="image") as err:
        build_alfred_parquet(raw, tmp_path / "pq", [SPLIT], num_shards=2)
    assert err.value.field == "images[0].image_name"


# --- item 8 / 10: poses, object positions, high_idx --------------------------------------------------


@pytest.mark.parametrize(
    "old, new, field",
    [
        ('"rotation":', '"rotation":NaN,"_r":', "scene.init_action.rotation"),
        ('"x":', '"x":Infinity,"_x":', "scene.init_action.x"),
        ('"z":', '"z":1e308,"_z":', "scene.init_action.z"),
        ('"horizon":', '"horizon":-Infinity,"_h":', "scene.init_action.horizon"),
        ('"x":', '"x":1' + "0" * 400 + ',"_x":', "scene.init_action.x"),
    ],
)
def test_bad_start_pose_names_trial_and_field(
    raw: Path, tmp_path: Path, old: str, new: str, field: str
) -> None:
    trial = _trials(raw)[1]
    f = trial / "traj_data.json"
    data = json.loads(f.read_text())
    init = json.dumps(data["scene"]["init_action"], separators=(",", ":"))
    text = f.read_text()
    assert init in text
    f.write_text(text.replace(init, init.replace(old, new, 1)))
    _assert_error_then_skipped(raw, tmp_path, f, field)


def test_bad_object_position_names_trial_and_field(raw: Path, tmp_path: Path) -> None:
    trial = _trials(raw)[1]
    f = _edit(trial, lambda d: d["scene"]["object_poses"][2]["position"].update(z=float("nan")))
    _assert_error_then_skipped(raw, tmp_path, f, "scene.object_poses[2].position.z")


@pytest.mark.parametrize("value", ["1", 1.5, -1, None, 10**400, True])
def test_bad_high_idx_names_trial_and_field(raw: Path, tmp_path: Path, value) -> None:
    f = _edit(_trials(raw)[1], lambda d: d["plan"]["low_actions"][3].update(high_idx=value))
    _assert_error_then_skipped(raw, tmp_path, f, "plan.low_actions[3].high_idx", match="high_idx")


def test_high_idx_going_backwards_is_an_error(raw: Path, tmp_path: Path) -> None:
    trial = _trials(raw)[1]
    lows = json.loads((trial / "traj_data.json").read_text())["plan"]["low_actions"]
    j = next(j for j, low in enumerate(lows) if low["high_idx"] > 0)
    f = _edit(trial, lambda d: d["plan"]["low_actions"][j + 1].update(high_idx=0))
    _assert_error_then_skipped(raw, tmp_path, f, f"plan.low_actions[{j + 1}].high_idx")


def test_maps_refuse_non_finite_pose_naming_trial(raw: Path, tmp_path: Path) -> None:
    row = dict(_load(raw, tmp_path)[0])
    semantic_maps(row)  # fine as loaded
    for key, value in (("rotation", float("nan")), ("x", float("inf")), ("z", 1e308)):
        bad = dict(row, start_pose=dict(row["start_pose"], **{key: value}))
        with pytest.raises(ValueError, match=f"start_pose.{key}") as err:
            semantic_maps(bad)
        assert row["trial"] in str(err.value)


# --- item 5 / 10: shard sets and broken shards -----------------------------------------------------------


@pytest.fixture
def built(raw: Path, tmp_path: Path) -> Path:
    out = tmp_path / "pq"
    originals = _trials(raw)
    for k in range(2):  # 6 trials in 4 shards
        for trial in originals:
            shutil.copytree(trial, trial.parent.with_name(f"{trial.parent.name}-{k}") / trial.name)
    build_alfred_parquet(raw, out, [SPLIT], num_shards=4)
    return out


def _shard(built: Path, i: int, n: int = 4) -> Path:
    return built / "data" / f"{SPLIT}-{i:05d}-of-{n:05d}.parquet"


@pytest.mark.parametrize("streaming", [False, True])
def test_missing_shard_is_an_error_naming_it(built: Path, streaming: bool) -> None:
    assert len(load_alfred(built, SPLIT)) > 0
    _shard(built, 2).unlink()
    with pytest.raises(AlfredFormatError, match=f"{SPLIT}-00002-of-00004.parquet") as err:
        load_alfred(built, SPLIT, streaming=streaming)
    assert "missing" in str(err.value)


@pytest.mark.parametrize(
    "name", ["{s}-00001-of-00004 (copy).parquet", "{s}-00004-of-00004.parquet", "{s}-00000-of-00002.parquet"]
)
def test_extra_or_stray_shard_is_an_error_naming_it(built: Path, name: str) -> None:
    extra = built / "data" / name.format(s=SPLIT)
    shutil.copy(_shard(built, 1), extra)
    with pytest.raises(AlfredFormatError, match=re.escape(extra.name)):
        load_alfred(built, SPLIT)
    with pytest.raises(AlfredFormatError):
        load_alfred(built, SPLIT, streaming=True, skip_invalid=True)


@pytest.mark.parametrize("kind", ["zero_bytes", "truncated", "not_parquet", "missing_column", "wrong_type"])
def test_broken_shard_is_an_error_naming_file(built: Path, kind: str) -> None:
    shard = _shard(built, 1)
    if kind == "zero_bytes":
        shard.write_bytes(b"")
    elif kind == "truncated":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    elif kind == "not_parquet":
        shard.write_bytes(b"PAR1" + b"\0" * 100)
    else:
        table = pq.read_table(shard)
        if kind == "missing_column":
            table = table.drop_columns(["high_idx"])
        else:
            table = table.set_column(
                table.column_names.index("goal"), "goal", pa.array(range(table.num_rows), pa.int64())
            )
        pq.write_table(table, shard)
    for kw in ({}, {"skip_invalid": True}, {"streaming": True}):
        with pytest.raises(AlfredFormatError) as err:
            load_alfred(built, SPLIT, **kw)
        assert err.value.file == str(shard), err.value
        if kind in ("missing_column", "wrong_type"):
            assert err.value.field == {"missing_column": "high_idx", "wrong_type": "goal"}[kind]


def _rewrite_shard(shard: Path, fn) -> None:
    rows = pq.read_table(shard).to_pylist()
    fn(rows)
    schema = pq.read_schema(shard)
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), shard)


@pytest.mark.parametrize(
    "field, edit",
    [
        ("start_pose.rotation", lambda r: r["start_pose"].update(rotation=float("nan"))),
        ("start_pose.x", lambda r: r["start_pose"].update(x=float("inf"))),
        ("object_positions.z", lambda r: r["object_positions"]["z"].__setitem__(1, float("nan"))),
        ("reachable_positions.x", lambda r: r["reachable_positions"]["x"].__setitem__(0, 3e38)),
        ("high_idx", lambda r: r["high_idx"].__setitem__(0, -4)),
        ("actions", lambda r: r["actions"].__setitem__(0, 13)),  # ClassLabel ids are 0 .. 12
    ],
)
def test_bad_row_in_a_shard_names_file_trial_and_field(built: Path, tmp_path: Path, field: str, edit) -> None:
    shard = _shard(built, 3)
    trial = pq.read_table(shard, columns=["trial"]).column("trial")[0].as_py()
    _rewrite_shard(shard, lambda rows: edit(rows[0]))
    with pytest.raises(AlfredFormatError, match=trial) as err:
        load_alfred(built, SPLIT)
    assert err.value.file == str(shard) and err.value.field.endswith(field), err.value
    whole = pq.read_table(shard).num_rows
    report = tmp_path / "r.jsonl"
    for streaming in (False, True):
        ds = load_alfred(built, SPLIT, skip_invalid=True, streaming=streaming, report_path=report)
        trials = [r["trial"] for r in ds]
        assert len(trials) > 0 and trials.count(trial) == whole - 1
        skipped = SkipReport.read(report).skipped
        assert len(skipped) == 1 and skipped[0]["file"] == str(shard) and skipped[0]["field"].endswith(field)


def _as_an_earlier_build(shard: Path) -> None:
    """Rewrite `shard` as builds before ClassLabel actions wrote it: action names in a string column."""
    labels = ACTION_LABELS
    rows = pq.read_table(shard).to_pylist()
    for row in rows:
        row["actions"] = labels.int2str(row["actions"])
    earlier = datasets.Features({**FEATURES, "actions": datasets.List(datasets.Value("string"))})
    pq.write_table(pa.Table.from_pylist(rows, schema=earlier.arrow_schema), shard)


def test_shards_of_an_earlier_build_are_read_with_action_ids(built: Path, tmp_path: Path) -> None:
    want = load_alfred(built, SPLIT, cache_dir=str(tmp_path / "a"))["actions"][:]
    for i in range(4):
        _as_an_earlier_build(_shard(built, i))
    assert pq.read_schema(_shard(built, 0)).field("actions").type == pa.list_(pa.string())
    for streaming in (False, True):
        ds = load_alfred(built, SPLIT, streaming=streaming, cache_dir=str(tmp_path / "b"))
        assert ds.features == FEATURES and [r["actions"] for r in ds] == want
    shard = _shard(built, 3)
    trial = pq.read_table(shard, columns=["trial"]).column("trial")[0].as_py()
    _rewrite_shard(shard, lambda rows: rows[0]["actions"].__setitem__(0, "Teleport"))
    with pytest.raises(AlfredFormatError, match=trial) as err:
        load_alfred(built, SPLIT, cache_dir=str(tmp_path / "c"))
    assert err.value.file == str(shard) and err.value.field == "actions" and "'Teleport'" in str(err.value)


def test_hub_dataset_gets_the_same_checks(built: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import huggingface_hub

    def snapshot_download(repo_id: str, repo_type: str, allow_patterns: list[str]) -> str:
        assert (repo_id, repo_type) == (
            "me/alfred",
            "dataset",
        ) and f"data/{SPLIT}-*.parquet" in allow_patterns
        return str(built)

    class Api:
        def list_repo_files(self, repo_id: str, repo_type: str) -> list[str]:
            return sorted(p.relative_to(built).as_posix() for p in built.rglob("*") if p.is_file())

    monkeypatch.setattr(huggingface_hub, "snapshot_download", snapshot_download)
    monkeypatch.setattr(huggingface_hub, "HfApi", Api)
    assert load_alfred("me/alfred", SPLIT)["trial"] == load_alfred(built, SPLIT)["trial"]
    _shard(built, 2).unlink()
    for streaming in (False, True):
        with pytest.raises(AlfredFormatError, match=f"{SPLIT}-00002-of-00004.parquet"):
            load_alfred("me/alfred", SPLIT, streaming=streaming)


def test_undecodable_frame_in_a_shard_is_found_at_load(built: Path, tmp_path: Path) -> None:
    cache = str(tmp_path / "cache")
    rows = len(load_alfred(built, SPLIT, cache_dir=cache))  # sound shards: checked once, then remembered
    shard = _shard(built, 2)
    trial = pq.read_table(shard, columns=["trial"]).column("trial")[0].as_py()
    _rewrite_shard(shard, lambda rows: rows[0]["frames"][1].update(bytes=b"\x89PNG\r\n\x1a\n garbage"))
    with pytest.raises(AlfredFormatError, match=re.escape(trial)) as err:
        load_alfred(built, SPLIT, cache_dir=cache)
    assert err.value.file == str(shard) and err.value.field == "frames" and "frame 1" in str(err.value)
    assert len(load_alfred(built, SPLIT, skip_invalid=True, cache_dir=cache)) == rows - 1
    with pytest.raises(AlfredFormatError, match="frame 1"):
        load_alfred(built, SPLIT, streaming=True)


# --- item 11: the cache key covers the layouts; leftovers of killed builds are cleaned --------------------


def test_editing_a_layout_changes_the_rows(raw: Path, tmp_path: Path) -> None:
    cache = str(tmp_path / "cache")
    before = load_alfred(raw, SPLIT, cache_dir=cache)[0]
    layout = raw / "layouts" / f"{before['floor_plan']}-layout.npy"
    arr = np.load(layout)
    np.save(layout, np.concatenate([arr, [[9.75, -9.75]]]))
    after = load_alfred(raw, SPLIT, cache_dir=cache)[0]
    assert len(after["reachable_positions"]["x"]) == len(before["reachable_positions"]["x"]) + 1
    opened = raw / "layouts" / f"{before['floor_plan']}-openable.json"
    entries = json.loads(opened.read_text())
    entries["Drawer|+09.00|+00.50|-09.00"] = [0, 0, 0, 30]
    opened.write_text(json.dumps(entries))
    again = load_alfred(raw, SPLIT, cache_dir=cache)[0]
    assert "Drawer" in again["object_positions"]["class"] and 9.0 in again["object_positions"]["x"]


_HOLD = """
import importlib.util, sys, time
from pathlib import Path
spec = importlib.util.spec_from_file_location("atomic", sys.argv[2])  # stdlib only: starts fast
atomic = importlib.util.module_from_spec(spec)
spec.loader.exec_module(atomic)
with atomic.atomic_directory(Path(sys.argv[1])) as tmp:
    (tmp / "part.parquet").write_bytes(b"half")
    print(tmp, flush=True)
    time.sleep(60)
"""


def _holder(out: Path) -> tuple[subprocess.Popen, Path]:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(out), str(ROOT / "liam_hf/data/atomic.py")],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline().strip()
    assert line, "the holder did not start"
    return proc, Path(line)


def test_leftovers_of_killed_builds_are_cleaned_but_live_ones_kept(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "pq"
    live, live_tmp = _holder(out)
    try:
        killed, killed_tmp = _holder(out)  # starting, it leaves the live builder's folder alone
        killed.send_signal(signal.SIGKILL)
        killed.wait()
        # not this package's name pattern, or a pid that is running (the instant before a builder locks)
        foreign = [
            tmp_path / f".{out.name}.tmp-mine",
            tmp_path / "notes.tmp",
            tmp_path / f".{out.name}.tmp-{os.getpid()}-abcdef",
        ]
        for f in foreign:
            f.mkdir()
        assert killed_tmp.is_dir() and live_tmp.is_dir()
        build_alfred_parquet(raw, out, [SPLIT], num_shards=2)
        assert not killed_tmp.exists()  # a killed build's folder is removed
        assert live_tmp.is_dir() and (live_tmp / "part.parquet").is_file()  # a running one is left alone
        assert all(f.is_dir() for f in foreign)  # folders this package did not create are left alone
        assert (out / "build_report.json").is_file()
    finally:
        live.kill()
        live.wait()


@pytest.mark.slow
def test_killed_build_leaves_nothing_complete_and_a_rebuild_finishes(raw: Path, tmp_path: Path) -> None:
    out = tmp_path / "pq"
    cmd = [sys.executable, str(ROOT / "datasets_scripts/build_alfred.py"), *_build_args(raw, out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(f".{out.name}.tmp-*/data/*.parquet")):
        time.sleep(0.01)
    proc.kill()
    proc.wait()
    assert not out.exists() or (out / "build_report.json").is_file()
    if out.exists():
        shutil.rmtree(out)
    assert subprocess.run(cmd, check=False, capture_output=True).returncode == 0
    assert (out / "build_report.json").is_file() and not list(tmp_path.glob(f".{out.name}.*"))
