"""Writing the synthetic mini-ALFRED.

Floor plans, trials per split, ``traj_data.json`` in ALFRED's ``json_2.1.0`` layout with raw frames, and the
per-floor-plan layout files; plus ``tree_digest`` for determinism checks.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from liam_hf.synthetic.catalogue import AGENT_Y, FLOOR_PLAN_BASE, ROOM_TASKS, UNSEEN_OFFSET
from liam_hf.synthetic.expert import Retry
from liam_hf.synthetic.floorplan import SYNTHETIC_FILE, FloorPlan, floor_plan_to_json, make_floor_plan
from liam_hf.synthetic.language import annotations, pick
from liam_hf.synthetic.planner import best_horizon, box_target, goal_states
from liam_hf.synthetic.tasks import Trial, make_trial


def _trial_json(
    fp: FloorPlan, trial: Trial, task_type: str, task_id: str, seed: int, anns: list[dict]
) -> dict:
    """The ``traj_data.json`` of a trial, ALFRED's ``json_2.1.0`` fields."""
    ep = trial.episode
    si, sj, start_r = trial.setup.start
    x, z = fp.xz(si, sj)
    return {
        "images": ep.images,
        "pddl_params": trial.pddl,
        "plan": {"high_pddl": ep.high_pddl, "low_actions": ep.low_actions},
        "scene": {
            "dirty_and_empty": False,
            "floor_plan": f"FloorPlan{fp.number}",
            "init_action": {
                "action": "TeleportFull",
                "horizon": 30,
                "rotateOnTeleport": True,
                "rotation": start_r * 90,
                "x": x,
                "y": AGENT_Y,
                "z": z,
            },
            "object_poses": [
                {
                    "objectName": name,
                    "position": {"x": p[0], "y": p[1], "z": p[2]},
                    "rotation": {"x": 0.0, "y": float(rot), "z": 0.0},
                }
                for name, p, rot in trial.setup.init
            ],
            "object_toggles": [],
            "random_seed": seed,
            "scene_num": fp.number,
        },
        "task_id": task_id,
        "task_type": task_type,
        "turk_annotations": {"anns": anns},
    }


def _write_layouts(fp: FloorPlan, out: Path) -> None:
    """ALFRED's per-floor-plan layout files and the synthetic room itself.

    The layout files hold reachable positions, object classes and openable receptacles;
    ``FloorPlanN-synthetic.json`` is what environments rebuild the world from.
    """
    (out / SYNTHETIC_FILE.format(number=fp.number)).write_text(
        json.dumps(floor_plan_to_json(fp), sort_keys=True)
    )
    pts = sorted((fp.xz(i, j) for i, j in fp.reachable), key=lambda p: (p[1], p[0]))
    arr = np.array(pts, dtype=np.float64).reshape(-1, 2)
    with open(out / f"FloorPlan{fp.number}-layout.npy", "wb") as f:
        np.save(f, arr)
    classes = [r.cls for r in fp.receptacles]
    if fp.lamp_id:
        classes.append("DeskLamp")
    if any(r.kind == "sink" for r in fp.receptacles):
        classes += ["SinkBasin", "Faucet"]
    classes += fp.object_classes
    seen: list[str] = []
    for c in classes:
        if c not in seen:
            seen.append(c)
    (out / f"FloorPlan{fp.number}-objects.json").write_text(json.dumps(seen))
    openable = {}
    for rec in sorted(fp.receptacles, key=lambda r: r.oid):
        if rec.kind == "lamp":
            continue
        t = box_target(rec)
        goals = goal_states(fp, t)
        cx, cz = t.aim[0], t.aim[2]
        g = min(goals, key=lambda s: (math.hypot(fp.xz(s[0], s[1])[0] - cx, fp.xz(s[0], s[1])[1] - cz), s))
        gx, gz = fp.xz(g[0], g[1])
        openable[rec.oid] = [gx, gz, 90 * g[2], best_horizon(fp, g, t.aim)]
    (out / f"FloorPlan{fp.number}-openable.json").write_text(json.dumps(openable))


def _assign(n: int, rng: np.random.Generator, floor_plans: list[FloorPlan]) -> list[tuple[FloorPlan, str]]:
    """N (floor plan, task type) pairs, cycling through floor plans and their tasks for balance."""
    out = []
    order = list(range(len(floor_plans)))
    for k in range(n):
        if k % len(order) == 0:
            rng.shuffle(order)
        fp = floor_plans[order[k % len(order)]]
        out.append((fp, pick(rng, list(ROOM_TASKS[fp.room]))))
    return out


def generate_synthetic_alfred(
    root: str | os.PathLike,
    num_train: int = 160,
    num_valid: int = 20,
    seed: int = 0,
    *,
    num_floor_plans: int = 12,
    num_unseen_floor_plans: int = 4,
    annotations_per_trial: int = 3,
    render: bool = True,
    overwrite: bool = False,
    workers: int | None = None,
) -> Path:
    """Write a synthetic mini-ALFRED under ``root`` and return ``root``.

    Layout (as ALFRED): ``root/json_2.1.0/{train,valid_seen,valid_unseen}/<task_type>-<obj>-<mrecep>-
    <recep>-<scene>/trial_T<...>/traj_data.json`` plus ``raw_images/000000000.png ...`` (one frame
    before each low action and one after the last), and ``root/layouts/FloorPlanN-{layout.npy,
    objects.json,openable.json}``. ``num_valid`` trials go to each of valid_seen (floor plans of train)
    and valid_unseen (``num_unseen_floor_plans`` floor plans never used in train). The same arguments
    give byte-identical files. The output is built in a temporary folder beside ``root`` and moved in
    at the end, so a failed run leaves nothing that looks complete. ``render=False`` skips the frames
    (for quick tests of the annotations). ``workers`` processes (default: one per CPU core) write the
    trials; the files are the same for any number.
    """
    root = Path(root)
    if num_train < 1 or num_valid < 0:
        raise ValueError(f"num_train must be >= 1 and num_valid >= 0, got {num_train}, {num_valid}")
    if num_floor_plans < 1 or num_unseen_floor_plans < 1:
        raise ValueError("num_floor_plans and num_unseen_floor_plans must be >= 1")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    for sub in ("json_2.1.0", "layouts"):
        if (root / sub).exists() and not overwrite:
            raise FileExistsError(f"{root / sub} exists; pass overwrite=True (--overwrite) to replace it")
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".synthetic-", dir=root))
    try:
        _generate(tmp, num_train, num_valid, seed, num_floor_plans, num_unseen_floor_plans,
                  annotations_per_trial, render, workers or os.cpu_count() or 1)  # fmt: skip
        for sub in ("json_2.1.0", "layouts"):
            if (root / sub).exists():
                shutil.rmtree(root / sub)
            os.replace(tmp / sub, root / sub)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def _room_kinds(n: int) -> list[str]:
    """Half kitchens (they have the most task types), the rest living rooms and bedrooms."""
    cycle = ["kitchen", "living", "kitchen", "bedroom"]
    return [cycle[k % len(cycle)] for k in range(n)]


def _floor_plans(seed_seq: np.random.SeedSequence, n_fp: int, n_unseen: int) -> tuple[list, list]:
    """The floor plans of train / valid_seen and those of valid_unseen, numbered per room kind."""
    fp_rng = np.random.default_rng(seed_seq)
    counters = {k: 0 for k in FLOOR_PLAN_BASE}
    seen_fps, unseen_fps = [], []
    for k, room in enumerate(_room_kinds(n_fp) + _room_kinds(n_unseen)):
        unseen = k >= n_fp
        base = FLOOR_PLAN_BASE[room] + (UNSEEN_OFFSET if unseen else 0)
        if unseen and k == n_fp:
            counters = {kk: 0 for kk in FLOOR_PLAN_BASE}
        number = base + counters[room]
        counters[room] += 1
        if counters[room] > UNSEEN_OFFSET:
            raise ValueError(f"at most {UNSEEN_OFFSET} floor plans of a kind")
        (unseen_fps if unseen else seen_fps).append(make_floor_plan(fp_rng, room, number))
    return seen_fps, unseen_fps


def _generate(out: Path, num_train: int, num_valid: int, seed: int, n_fp: int, n_unseen: int,
              n_ann: int, render: bool, workers: int) -> None:  # fmt: skip
    ss = np.random.SeedSequence([seed, 20260])
    fp_seed, assign_seed, trial_seed = ss.spawn(3)
    seen_fps, unseen_fps = _floor_plans(fp_seed, n_fp, n_unseen)
    layouts = out / "layouts"
    layouts.mkdir(parents=True)
    for fp in seen_fps + unseen_fps:
        _write_layouts(fp, layouts)
    arng = np.random.default_rng(assign_seed)
    jobs = [("train", a) for a in _assign(num_train, arng, seen_fps)]
    jobs += [("valid_seen", a) for a in _assign(num_valid, arng, seen_fps)]
    jobs += [("valid_unseen", a) for a in _assign(num_valid, arng, unseen_fps)]
    for split in ("train", "valid_seen", "valid_unseen"):
        (out / "json_2.1.0" / split).mkdir(parents=True)
    seeds = trial_seed.spawn(len(jobs))
    tasks = [(out / "json_2.1.0" / split, n, fp, task_type, s, n_ann, render)
             for n, ((split, (fp, task_type)), s) in enumerate(zip(jobs, seeds, strict=True))]  # fmt: skip
    if workers <= 1 or len(tasks) < 2:
        for task in tasks:
            _write_trial(*task)
        return
    # each trial depends only on its own seed, so the processes' files are those one process writes
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with ctx.Pool(min(workers, len(tasks))) as pool:
        for _ in pool.imap_unordered(_write_trial_task, tasks):
            pass


def _write_trial_task(task: tuple) -> None:
    _write_trial(*task)


def _write_trial(split_dir: Path, n: int, fp: FloorPlan, task_type: str, seed: np.random.SeedSequence,
                 n_ann: int, render: bool) -> None:  # fmt: skip
    """Make trial number ``n`` (up to 50 attempts) and write its folder.

    traj_data.json and raw_images/ (its files depend only on the arguments).
    """
    rng = np.random.default_rng(seed)
    world_seed = int(rng.integers(1 << 31))  # the trial's scene.random_seed: the world's own randomness
    for attempt in range(50):
        try:
            trial = make_trial(fp, rng, task_type, render, world_seed)  # frames painted when written
            break
        except Retry:
            if attempt == 49:
                raise RuntimeError(f"could not make a {task_type} trial in FloorPlan{fp.number}") from None
    base_time = 1767225600  # 2026-01-01, trial names are made-up timestamps
    stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime(base_time + 37 * n + int(rng.integers(30))))
    task_id = f"trial_T{stamp}_{int(rng.integers(10**6)):06d}"
    pd = trial.pddl
    obj_name = pd["object_target"] + ("Sliced" if pd["object_sliced"] else "")
    recep = pd["toggle_target"] if task_type == "look_at_obj_in_light" else pd["parent_target"]
    folder = split_dir / f"{task_type}-{obj_name}-None-{recep}-{fp.number}" / task_id
    anns = annotations(rng, task_type, pd, trial.ann_steps, trial.src_cls, trial.setup.sliced, n_ann)
    data = _trial_json(fp, trial, task_type, task_id, world_seed, anns)
    (folder / "raw_images").mkdir(parents=True)
    (folder / "traj_data.json").write_text(json.dumps(data, indent=2, sort_keys=True))
    if render:
        for im, frame in zip(trial.episode.images, trial.episode.frames(), strict=True):
            (folder / "raw_images" / im["image_name"]).write_bytes(frame)


def tree_digest(root: str | os.PathLike) -> str:
    """sha256 over the relative paths and bytes of every file under root (for determinism checks)."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(b"\0")
            h.update(p.read_bytes())
    return h.hexdigest()
