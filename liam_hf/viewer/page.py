r"""One self-contained HTML page per episode, and the index listing them.

Everything that comes from a data or predictions file is escaped: text with `html.escape`, the JSON payload
with ``<`` written as ``\u003c`` so no string can close its ``<script>`` element; the page's Content
Security Policy allows no network access. Beside the script-driven panels the page holds a plain table with
one row per step (true and predicted action and object), so it reads without JavaScript too.
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from typing import Any

from liam_hf.processing.processing_liam import INTERACTION_ACTIONS
from liam_hf.viewer.episode import ViewEpisode
from liam_hf.viewer.images import (
    AGENT_SIZE,
    channel_colors,
    encode_maps,
    frame_data_uri,
    map_window,
    paint_order,
)
from liam_hf.viewer.template import CSS, EPISODE_PAGE, INDEX_PAGE, JS

#: Map channels ticked when a page opens (all base channels; object channels start off).
DEFAULT_CHANNELS = (0, 1, 2, 3)


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def script_json(obj: Any) -> str:
    """JSON safe inside a ``<script>`` element: no ``<``, so no ``</script>`` or ``<!--``."""
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False).replace("<", "\\u003c")


def step_status(ep: ViewEpisode, t: int) -> str:
    """Strip class of step t.

    Ok, bad (action differs, or failed in a rollout), objbad (object differs on an interaction), none (nothing
    to compare).
    """
    pred = ep.prediction
    if pred is None and ep.source == "rollout":
        return "bad" if t in ep.failures else "ok"
    if pred is None or t >= len(pred.actions):
        return "none"
    if pred.actions[t] != ep.actions[t]:
        return "bad"
    if ep.actions[t] in INTERACTION_ACTIONS and pred.objects[t] != ep.objects[t]:
        return "objbad"
    return "ok"


def _payload(ep: ViewEpisode, frame_size: int, jpeg_quality: int, fps: float) -> dict[str, Any]:
    pred = ep.prediction
    top, left, side = map_window(ep.maps, ep.poses)
    poses = ep.poses.copy()
    poses[:, 0] -= top
    poses[:, 1] -= left
    maps = ep.maps[:, :, top : top + side, left : left + side]
    return {
        "key": ep.key,
        "actions": ep.actions,
        "objects": ep.objects,
        "high_idx": ep.high_idx,
        "action_label": ep.action_label,
        "failures": {str(t): reason for t, reason in ep.failures.items()},
        "frames": [frame_data_uri(f, frame_size, jpeg_quality) for f in ep.frames],
        "maps": {
            "shape": list(maps.shape),
            "window": [top, left, side],
            "data": encode_maps(maps),
            "colors": channel_colors(len(ep.channels)),
            "order": paint_order(len(ep.channels)),
            "agent": AGENT_SIZE,
        },
        "poses": [[round(float(v), 2) for v in p] for p in poses],
        "prediction": None
        if pred is None
        else {
            "actions": pred.actions,
            "objects": pred.objects,
            "action_top3": pred.action_top3,
            "progress": pred.progress,
        },
        "fps": fps,
    }


def _step_rows(ep: ViewEpisode) -> str:
    pred = ep.prediction
    out = []
    for t, (action, obj) in enumerate(zip(ep.actions, ep.objects, strict=True)):
        has = pred is not None and t < len(pred.actions)
        p_action, p_object = (pred.actions[t], pred.objects[t]) if has else ("", "")
        p_top = f"{100 * pred.action_top3[t][0][1]:.1f}%" if has else ""
        progress = f"{100 * pred.progress[t]:.1f}%" if has else ""
        out.append(
            f'<tr data-step="{t}" data-true-action="{_e(action)}" data-true-object="{_e(obj)}" '
            f'data-pred-action="{_e(p_action)}" data-pred-object="{_e(p_object)}" '
            f'class="{step_status(ep, t)}"><td>{t}</td><td>{ep.high_idx[t]}</td><td>{_e(action)}</td>'
            f"<td>{_e(obj)}</td><td>{_e(p_action)}</td><td>{_e(p_object)}</td><td>{p_top}</td>"
            f"<td>{progress}</td></tr>"
        )
    return "\n".join(out)


def _strip(ep: ViewEpisode) -> str:
    pred = ep.prediction
    cells = []
    for t, action in enumerate(ep.actions):
        guess = pred.actions[t] if pred is not None and t < len(pred.actions) else "-"
        cells.append(
            f'<span data-step="{t}" class="{step_status(ep, t)}" title="{t}: {_e(action)} / '
            f'{_e(guess)}"></span>'
        )
    return "".join(cells)


def _channel_boxes(ep: ViewEpisode) -> str:
    colors = channel_colors(len(ep.channels))
    return "".join(
        f'<label><input type="checkbox" value="{c}"{" checked" if c in DEFAULT_CHANNELS else ""}> <span '
        f'class="sw" style="background:rgb{tuple(colors[c])}"></span> {_e(name)}</label>'
        for c, name in enumerate(ep.channels)
    )


def _meta(ep: ViewEpisode) -> str:
    facts = [("split", ep.split), ("task type", ep.task_type or "-"), ("floor plan", ep.floor_plan),
             ("annotation", ep.annotation_index), ("steps", ep.num_steps),
             ("frames", len(ep.frames) or "none (annotations only)")]  # fmt: skip
    if ep.accuracy is not None:
        facts.append(("accuracy (teacher-forced)", f"{100 * ep.accuracy:.1f}%"))
    facts += list(ep.extra.items())
    return " &middot; ".join(f"{_e(k)}: <b>{_e(v)}</b>" for k, v in facts)


def episode_page(ep: ViewEpisode, *, frame_size: int = 300, jpeg_quality: int = 75, fps: float = 4.0) -> str:
    """The HTML of one episode's page."""
    instructions = "".join(
        f'<li data-subgoal="{i}">{_e(text)}</li>' for i, text in enumerate(ep.instructions)
    )
    return EPISODE_PAGE.substitute(
        title=_e(f"{ep.task_id} #{ep.annotation_index} ({ep.split})"),
        css=CSS,
        meta=_meta(ep),
        channels=_channel_boxes(ep),
        goal=_e(ep.goal),
        instructions=instructions,
        last=ep.num_steps - 1,
        strip=_strip(ep),
        rows=_step_rows(ep),
        data=script_json(_payload(ep, frame_size, jpeg_quality, fps)),
        js=JS,
    )


def index_page(episodes: Sequence[ViewEpisode], title: str = "LIAM episodes", meta: str = "") -> str:
    """The HTML of index.html: one row per episode (link, split, task type, steps, accuracy or success)."""
    rows = []
    for ep in episodes:
        score = ep.extra.get("success", f"{100 * ep.accuracy:.1f}%" if ep.accuracy is not None else "-")
        rows.append(
            f'<tr><td><a href="{_e(ep.key)}.html">{_e(ep.task_id)} #{ep.annotation_index}</a></td>'
            f"<td>{_e(ep.split)}</td><td>{_e(ep.task_type or '-')}</td><td>{ep.num_steps}</td>"
            f"<td>{_e(score)}</td></tr>"
        )
    has_success = any("success" in ep.extra for ep in episodes)
    return INDEX_PAGE.substitute(
        title=_e(title),
        css=CSS,
        meta=_e(meta),
        score_header="success" if has_success else "accuracy",
        rows="\n".join(rows),
    )
