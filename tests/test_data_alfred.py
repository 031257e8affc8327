"""ALFRED reader: rows, objects, frames, bad input, and the real annotations in /work/shared/alfred."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import datasets
import numpy as np
import pytest
from liam_hf.processing.processing_liam import ACTIONS, NUM_REAL_ACTIONS, OBJECT_TO_ID

from liam_hf.data.alfred import FEATURES, AlfredFormatError, SkipReport, load_alfred

REAL = Path("/work/shared/alfred")
needs_real = pytest.mark.skipif(
    not (REAL / "json_2.1.0").is_dir(), reason="real ALFRED annotations not present"
)

# --- a tiny ALFRED folder written in the real layout --------------------------------------------------

NAV = {
    "MoveAhead_25": "MoveAhead",
    "RotateLeft_90": "RotateLeft",
    "RotateRight_90": "RotateRight",
    "LookDown_15": "LookDown",
    "LookUp_15": "LookUp",
}


def low_action(
    name: str, object_id: str | None = None, receptacle: str | None = None, high_idx: int = 0
) -> dict:
    api: dict = {"action": NAV.get(name, name), "forceAction": True}
    if object_id:
        api["objectId"] = object_id
    if receptacle:
        api["receptacleObjectId"] = receptacle
    args = {} if name in NAV else {"bbox": [1, 2, 3, 4], "point": [2, 3]}
    return {"api_action": api, "discrete_action": {"action": name, "args": args}, "high_idx": high_idx}


DEFAULT_LOWS = [
    low_action("LookDown_15"),
    low_action("MoveAhead_25"),
    low_action("RotateRight_90"),
    low_action("PickupObject", "Apple|+00.50|+00.90|+00.25", high_idx=1),
    low_action("MoveAhead_25", high_idx=2),
    low_action("PutObject", "Apple|+00.50|+00.90|+00.25", "Sink|+01.00|+00.80|+00.00|SinkBasin", high_idx=3),
]


def write_layouts(root: Path, floor_plan: str = "FloorPlan1", size: int = 7) -> None:
    """A square room of size x size reachable positions centred on (0, 0), one openable Cabinet."""
    layouts = root / "layouts"
    layouts.mkdir(parents=True, exist_ok=True)
    r = (np.arange(size) - size // 2) * 0.25
    xs, zs = np.meshgrid(r, r)
    np.save(layouts / f"{floor_plan}-layout.npy", np.stack([xs.ravel(), zs.ravel()], 1).astype(np.float64))
    (layouts / f"{floor_plan}-openable.json").write_text(
        json.dumps({"Cabinet|-01.25|+00.50|+00.00": [0, 0, 270, 30]})
    )
    (layouts / f"{floor_plan}-objects.json").write_text(json.dumps(["Apple", "Sink", "Cabinet"]))


def write_trial(
    root: Path,
    split: str = "valid_seen",
    task: str = "pick_and_place_simple-Apple-None-Sink-1",
    trial: str = "trial_T20190101_000000_000001",
    *,
    lows: list[dict] | None = None,
    num_anns: int = 2,
    frames: bool = False,
    plan: bool = True,
    start: dict | None = None,
    object_poses: list[dict] | None = None,
) -> Path:
    """Write json_2.1.0/<split>/<task>/<trial>/traj_data.json and return the trial folder.

    The tests splits are flat.
    """
    lows = DEFAULT_LOWS if lows is None else lows
    base = root / "json_2.1.0" / split
    trial_dir = base / trial if split.startswith("tests") else base / task / trial
    trial_dir.mkdir(parents=True, exist_ok=True)
    init = {
        "action": "TeleportFull",
        "horizon": 30,
        "rotateOnTeleport": True,
        "rotation": 0,
        "x": 0.0,
        "y": 0.9,
        "z": 0.0,
    }
    init.update(start or {})
    poses = (
        object_poses
        if object_poses is not None
        else [
            {
                "objectName": "Apple_1a2b",
                "position": {"x": 0.5, "y": 0.9, "z": 0.25},
                "rotation": {"x": 0, "y": 0, "z": 0},
            }
        ]
    )
    data: dict = {
        "scene": {
            "floor_plan": "FloorPlan1",
            "scene_num": 1,
            "init_action": init,
            "object_poses": poses,
            "object_toggles": [],
            "random_seed": 1,
            "dirty_and_empty": False,
        },
        "task_id": trial,
        "turk_annotations": {
            "anns": [
                {
                    "task_desc": f"  put the apple in the sink {i} ",
                    "high_descs": [" go to the apple", "pick it up "],
                    "votes": [1],
                }
                for i in range(num_anns)
            ]
        },
    }
    if plan:
        data["task_type"] = task.split("-")[0]
        data["pddl_params"] = {"object_target": "Apple"}
        data["plan"] = {"high_pddl": [], "low_actions": lows}
    if frames:
        data["images"] = _write_frames(trial_dir / "raw_images", lows)
    (trial_dir / "traj_data.json").write_text(json.dumps(data))
    return trial_dir


def _write_frames(raw: Path, lows: list[dict]) -> list[dict]:
    """Two 8 x 8 JPEG frames per low action (as ALFRED's smooth motion) and their `images` entries."""
    from PIL import Image

    raw.mkdir(exist_ok=True)
    images, k = [], 0
    for low_idx, low in enumerate(lows):
        for _ in range(2):
            Image.new("RGB", (8, 8), (k % 256, low_idx, 7)).save(raw / f"{k:09d}.jpg")
            images.append({"high_idx": low["high_idx"], "image_name": f"{k:09d}.png", "low_idx": low_idx})
            k += 1
    return images


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    write_layouts(tmp_path)
    write_trial(tmp_path, trial="trial_T20190101_000000_000001", frames=True)
    write_trial(
        tmp_path,
        task="look_at_obj_in_light-Apple-None-DeskLamp-1",
        trial="trial_T20190101_000000_000002",
        num_anns=3,
        lows=DEFAULT_LOWS[:3],
    )
    return tmp_path


# --- rows ------------------------------------------------------------------------------------------


def test_rows_columns_actions_objects(tiny: Path, tmp_path: Path) -> None:
    ds = load_alfred(tiny, "valid_seen", cache_dir=str(tmp_path / "cache"))
    assert len(ds) == 5 and ds.features == FEATURES
    row = ds[0]
    assert (
        row["trial"] == "look_at_obj_in_light-Apple-None-DeskLamp-1/trial_T20190101_000000_000002"
    )  # sorted
    assert row["goal"] == "put the apple in the sink 0" and row["instructions"] == [
        "go to the apple",
        "pick it up",
    ]
    assert row["task_type"] == "look_at_obj_in_light" and row["floor_plan"] == "FloorPlan1"
    assert [r["annotation_index"] for r in ds] == [0, 1, 2, 0, 1]
    full = ds[3]
    # actions are ClassLabel ids, as in any datasets classification column, named by the model's vocabulary
    labels = ds.features["actions"].feature
    assert isinstance(labels, datasets.ClassLabel) and labels.names == list(ACTIONS[:NUM_REAL_ACTIONS])
    assert full["actions"] == [labels.str2int(a) for a in labels.int2str(full["actions"])]
    assert full["actions"] == [ACTIONS.index(a) for a in labels.int2str(full["actions"])]  # the model's ids
    assert labels.int2str(full["actions"]) == [
        "LookDown_15",
        "MoveAhead_25",
        "RotateRight_90",
        "PickupObject",
        "MoveAhead_25",
        "PutObject",
        "<<stop>>",
    ]
    # receptacleObjectId wins over objectId; the class is the part before the first '|'
    assert full["objects"] == [None, None, None, "Apple", None, "Sink", None]
    assert full["high_idx"] == [0, 0, 0, 1, 2, 3, 3]
    assert full["start_pose"] == {"x": 0.0, "z": 0.0, "rotation": 0.0, "horizon": 30.0}
    assert full["object_positions"]["class"] == ["Apple", "Cabinet"]  # scene object + openable receptacle
    assert full["object_positions"]["x"] == [0.5, -1.25]
    assert len(full["reachable_positions"]["x"]) == 49


def test_frames_first_image_per_low_action_plus_last(tiny: Path, tmp_path: Path) -> None:
    ds = load_alfred(tiny, "valid_seen", cache_dir=str(tmp_path / "cache"))
    row = ds[3]
    assert len(row["frames"]) == len(row["actions"]) == 7
    # image_name says .png, the file is .jpg; frames k = first image of low action k (index 2k), then the last
    reds = [np.asarray(im)[0, 0, 0] for im in row["frames"]]
    assert np.allclose(reds, [0, 2, 4, 6, 8, 10, 11], atol=3)
    assert ds[0]["frames"] == []  # no raw_images: no pixels


def test_annotations_first_and_streaming_match(tiny: Path, tmp_path: Path) -> None:
    first = load_alfred(tiny, "valid_seen", annotations="first", cache_dir=str(tmp_path / "cache"))
    assert len(first) == 2 and set(first["annotation_index"]) == {0}
    stream = load_alfred(tiny, "valid_seen", streaming=True)
    full = load_alfred(tiny, "valid_seen", cache_dir=str(tmp_path / "cache"))
    streamed = list(stream)
    assert [(r["trial"], r["annotation_index"], r["actions"]) for r in streamed] == [
        (r["trial"], r["annotation_index"], r["actions"]) for r in full
    ]


def test_tests_split_has_no_plan(tmp_path: Path) -> None:
    write_layouts(tmp_path)
    write_trial(tmp_path, split="tests_seen", plan=False, num_anns=3)
    ds = load_alfred(tmp_path / "json_2.1.0", "tests_seen", cache_dir=str(tmp_path / "cache"))
    assert len(ds) == 3
    assert all(r["actions"] == [] and r["objects"] == [] and r["frames"] == [] for r in ds)
    assert ds[0]["task_type"] == ""


# --- bad input -------------------------------------------------------------------------------------


def _edit_json(f: Path, fn) -> None:
    d = json.loads(f.read_text())
    fn(d)
    f.write_text(json.dumps(d))


@pytest.mark.parametrize(
    "kind, field",
    [
        ("truncated", "<json>"),
        ("missing_field", "scene.init_action"),
        ("unknown_action", "plan.low_actions[1].discrete_action.action"),
        ("missing_frame", "images[4].image_name"),
        ("empty_goal", "turk_annotations.anns[0].task_desc"),
        ("missing_plan", "plan"),
    ],
)
def test_bad_input_names_file_and_field(tmp_path: Path, kind: str, field: str) -> None:
    write_layouts(tmp_path)
    good = write_trial(tmp_path, trial="trial_T20190101_000000_000001")
    bad = write_trial(tmp_path, trial="trial_T20190101_000000_000002", frames=True)
    f = bad / "traj_data.json"
    if kind == "truncated":
        f.write_text(f.read_text()[:200])
    elif kind == "missing_field":
        _edit_json(f, lambda d: d["scene"].pop("init_action"))
    elif kind == "unknown_action":
        _edit_json(f, lambda d: d["plan"]["low_actions"][1]["discrete_action"].update(action="Teleport_99"))
    elif kind == "missing_frame":
        (bad / "raw_images" / "000000004.jpg").unlink()
    elif kind == "missing_plan":
        _edit_json(f, lambda d: d.pop("plan"))
    elif kind == "empty_goal":
        _edit_json(f, lambda d: d["turk_annotations"]["anns"][0].update(task_desc="  "))
    with pytest.raises(AlfredFormatError) as err:
        load_alfred(tmp_path, "valid_seen", cache_dir=str(tmp_path / "cache"))
    assert str(f) in str(err.value) and err.value.field == field
    # skip_invalid: the good trial stays, the bad one is reported with its reason
    report = tmp_path / "skipped.json"
    ds = load_alfred(
        tmp_path, "valid_seen", skip_invalid=True, report_path=report, cache_dir=str(tmp_path / "c2")
    )
    assert len(ds) == 2 and set(ds["task_id"]) == {good.name}
    skipped = SkipReport.read(report).skipped
    assert len(skipped) == 1 and skipped[0]["file"] == str(f) and skipped[0]["field"] == field
    # streaming: the same trial is skipped (and reported) while iterating
    stream = load_alfred(tmp_path, "valid_seen", streaming=True, skip_invalid=True, report_path=report)
    assert {r["task_id"] for r in stream} == {good.name}
    assert [e["file"] for e in SkipReport.read(report).skipped] == [str(f)]


def test_unknown_object_class_error_or_no_object(tmp_path: Path) -> None:
    write_layouts(tmp_path)
    lows = [low_action("PickupObject", "Teapot|+00.50|+00.90|+00.25")]
    write_trial(tmp_path, lows=lows)
    with pytest.raises(AlfredFormatError, match="Teapot") as err:
        load_alfred(tmp_path, "valid_seen", cache_dir=str(tmp_path / "cache"))
    assert err.value.field == "plan.low_actions[0].api_action.objectId"
    report = tmp_path / "r.json"
    ds = load_alfred(
        tmp_path,
        "valid_seen",
        unknown_objects="no_object",
        report_path=report,
        cache_dir=str(tmp_path / "c2"),
    )
    assert ds[0]["objects"] == [None, None]
    assert SkipReport.read(report).unknown_objects == {"Teapot": 1}


def test_missing_source_or_split_is_a_clear_error(tiny: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such folder"):
        load_alfred(tiny / "nowhere" / "json_2.1.0", "valid_seen")
    with pytest.raises(FileNotFoundError, match="splits present"):
        load_alfred(tiny, "valid_unseen")


def test_missing_layout_is_a_clear_error(tmp_path: Path) -> None:
    write_trial(tmp_path)
    with pytest.raises(AlfredFormatError, match="layouts_dir"):
        load_alfred(tmp_path, "valid_seen", cache_dir=str(tmp_path / "cache"))


# --- the real annotations ----------------------------------------------------------------------------


def _check_plan_rows(ds) -> None:
    for r in ds.select_columns(["actions", "objects", "high_idx"]):
        stop = ds.features["actions"].feature.str2int("<<stop>>")
        assert r["actions"][-1] == stop and stop not in r["actions"][:-1]
        assert len(r["objects"]) == len(r["actions"]) == len(r["high_idx"])
        assert all(o is None or o in OBJECT_TO_ID for o in r["objects"])


@needs_real
@pytest.mark.parametrize("split, rows", [("valid_seen", 820), ("valid_unseen", 821)])
def test_real_valid_splits(split: str, rows: int) -> None:
    ds = load_alfred(REAL, split)
    assert len(ds) == rows
    _check_plan_rows(ds)
    assert len(load_alfred(REAL, split, annotations="first")) in (251, 255)


@needs_real
@pytest.mark.parametrize("split, rows", [("tests_seen", 1533), ("tests_unseen", 1529)])
def test_real_tests_splits_load(split: str, rows: int) -> None:
    ds = load_alfred(REAL, split)
    assert len(ds) == rows and all(a == [] for a in ds["actions"])


@needs_real
def test_real_train_split() -> None:
    """21,025 rows; about 7-17 s on these 2 CPUs without the datasets cache (< 1 s with it)."""
    ds = load_alfred(REAL, "train")
    assert len(ds) == 21025
    _check_plan_rows(ds)


@needs_real
def test_original_samples_with_images_and_frames(tmp_path: Path) -> None:
    """The untouched original format (images list + masks) reads; with raw_images/ it yields T frames."""
    ds = load_alfred(
        REAL / "original_samples", "train", layouts_dir=REAL / "layouts", cache_dir=str(tmp_path / "c")
    )
    assert len(ds) > 0 and all(r["frames"] == [] for r in ds)  # no pixels in the copy
    src = next((REAL / "original_samples/json_2.1.0/valid_seen").glob("*/*/traj_data.json"))
    dst = tmp_path / "root/json_2.1.0/valid_seen" / src.parent.parent.name / src.parent.name
    dst.mkdir(parents=True)
    shutil.copy(src, dst / "traj_data.json")
    from PIL import Image

    (dst / "raw_images").mkdir()
    for image in json.loads(src.read_text())["images"]:
        Image.new("RGB", (4, 4)).save(dst / "raw_images" / Path(image["image_name"]).with_suffix(".jpg"))
    rows = load_alfred(
        tmp_path / "root", "valid_seen", layouts_dir=REAL / "layouts", cache_dir=str(tmp_path / "c2")
    )
    assert all(len(r["frames"]) == len(r["actions"]) for r in rows)
