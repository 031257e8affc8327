"""The episode viewer: pages for synthetic and real-annotation episodes, predictions, maps, GIFs, Chromium."""

from __future__ import annotations

import io
import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from training_utils import REAL_ALFRED, synthetic_root, tiny_train_config

from liam_hf.evaluation.predictions import PredictionsFormatError, read_predictions, write_predictions
from liam_hf.viewer import dataset_episodes, episode_page, prediction_episodes, write_views
from liam_hf.viewer.browser import Chromium, find_chromium
from liam_hf.viewer.images import decode_maps, decode_zero_runs, encode_maps, encode_zero_runs, quantize_maps

needs_real = pytest.mark.skipif(
    not (REAL_ALFRED / "json_2.1.0").is_dir(), reason="real ALFRED annotations absent"
)


class PageParser(HTMLParser):
    """The step rows, strip cells, sub-goals and scripts of a viewer page."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[dict[str, str]] = []
        self.strip: list[dict[str, str]] = []
        self.scripts: list[tuple[dict[str, str], str]] = []
        self._in_strip = False
        self._script: dict[str, str] | None = None
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "tr" and "data-step" in a:
            self.rows.append(a)
        elif tag == "div" and a.get("id") == "strip":
            self._in_strip = True
        elif tag == "span" and self._in_strip:
            self.strip.append(a)
        elif tag == "script":
            self._script = a
            self.scripts.append((a, ""))

    def handle_endtag(self, tag: str) -> None:
        if tag == "div":
            self._in_strip = False
        if tag == "script":
            self._script = None

    def handle_data(self, data: str) -> None:
        if self._script is not None:
            attrs, text = self.scripts[-1]
            self.scripts[-1] = (attrs, text + data)
        else:
            self.text.append(data)

    def payload(self) -> dict:
        (text,) = [t for a, t in self.scripts if a.get("id") == "episode-data"]
        return json.loads(text)


def parse(html_text: str) -> PageParser:
    p = PageParser()
    p.feed(html_text)
    return p


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


def _check_steps(page: PageParser, ep) -> None:
    """Every step is in the page's table, in order, with its true action and object, and in the payload."""
    assert [int(r["data-step"]) for r in page.rows] == list(range(ep.num_steps))
    assert [r["data-true-action"] for r in page.rows] == ep.actions
    assert [r["data-true-object"] for r in page.rows] == [o or "" for o in ep.objects]
    assert len(page.strip) == ep.num_steps
    data = page.payload()
    assert data["actions"] == ep.actions and len(data["poses"]) == ep.num_steps
    assert data["maps"]["shape"][0] == ep.num_steps


def test_synthetic_pages_show_every_step_with_frames(synth, tmp_path):
    episodes = dataset_episodes(str(synth), ["valid_seen", "valid_unseen"], max_episodes=2)
    assert len(episodes) == 4 and {e.split for e in episodes} == {"valid_seen", "valid_unseen"}
    index = write_views(episodes, tmp_path)
    links = [a for a in parse(index.read_text()).text if a.startswith("trial_")]
    assert len(links) == 4
    for ep in episodes:
        page = parse((tmp_path / f"{ep.key}.html").read_text(encoding="utf-8"))
        _check_steps(page, ep)
        frames = page.payload()["frames"]
        assert len(frames) == ep.num_steps and all(f.startswith("data:image/jpeg;base64,") for f in frames)
        assert {c["class"] for c in page.strip} == {"none"}  # no predictions: nothing to compare


@needs_real
def test_real_annotation_pages_without_frames(tmp_path):
    episodes = dataset_episodes(str(REAL_ALFRED), ["valid_unseen"], max_episodes=2)
    index = write_views(episodes, tmp_path)
    for ep in episodes:
        assert ep.frames == [] and ep.num_steps > 10 and ep.maps.shape[1:] == (4, 60, 60)
        html_text = (tmp_path / f"{ep.key}.html").read_text(encoding="utf-8")
        page = parse(html_text)
        _check_steps(page, ep)
        assert page.payload()["frames"] == []
        assert "no frame" in "".join(page.text)
        assert ep.maps[-1, 1].sum() > 0  # the explored area is drawn from the annotations alone
    assert index.name == "index.html"


def test_text_from_the_data_cannot_escape_the_page(synth):
    (ep,) = dataset_episodes(str(synth), ["valid_seen"], max_episodes=1)
    evil = "</script><script>window.pwned=1</script><img src=x onerror=alert(1)>"
    ep.goal = evil
    ep.instructions[0] = evil
    ep.actions = list(ep.actions)
    page = parse(episode_page(ep))
    assert len(page.scripts) == 2  # the JSON payload and the viewer's own script, nothing injected
    assert page.payload()["key"] == ep.key
    assert evil in "".join(page.text)  # shown as text
    assert "<img src=x" not in episode_page(ep)


def test_map_code_round_trips():
    rng = np.random.default_rng(0)
    for data in (np.zeros(0, np.uint8), np.zeros(500, np.uint8), np.full(300, 7, np.uint8),
                 (rng.random(5000) < 0.05) * rng.integers(1, 256, 5000)):  # fmt: skip
        data = np.asarray(data, dtype=np.uint8)
        assert np.array_equal(decode_zero_runs(encode_zero_runs(data), len(data)), data)
    maps = np.cumsum(rng.random((30, 5, 60, 60)) < 0.002, axis=0).clip(0, 1) * rng.random((1, 5, 60, 60))
    maps[:, 2] = rng.random((30, 60, 60)) < 0.001  # a channel that goes down as well as up
    code = encode_maps(maps)
    assert np.array_equal(decode_maps(code, maps.shape), quantize_maps(maps))
    assert len(code) < maps.size / 10  # the differences of cumulative maps are mostly zero


def test_gif_per_episode(synth, tmp_path):
    (ep,) = dataset_episodes(str(synth), ["valid_seen"], max_episodes=1)
    write_views([ep], tmp_path, gif=True)
    gif = Image.open(tmp_path / f"{ep.key}.gif")
    assert gif.n_frames == ep.num_steps and gif.size == (464, 272)


@needs_real
def test_gif_of_an_episode_without_frames(tmp_path):
    (ep,) = dataset_episodes(str(REAL_ALFRED), ["valid_seen"], max_episodes=1)
    write_views([ep], tmp_path, gif=True)
    assert Image.open(tmp_path / f"{ep.key}.gif").n_frames == ep.num_steps


# --- predictions ------------------------------------------------------------------------------------------


def _fake_record(ep, wrong_every: int = 3) -> dict:
    """A predictions record for `ep` that gets every `wrong_every`-th action wrong."""
    n = ep.num_steps
    actions = [("RotateLeft_90" if a != "RotateLeft_90" else "MoveAhead_25") if t % wrong_every == 0 else a
               for t, a in enumerate(ep.actions)]  # fmt: skip
    return {
        "task_id": ep.task_id, "trial": ep.trial, "annotation_index": ep.annotation_index,
        "true_actions": ep.actions, "true_objects": ep.objects, "actions": actions,
        "objects": [o or "NoObject" for o in ep.objects],
        "action_top3": [[[a, 0.7], ["LookDown_15", 0.2], ["LookUp_15", 0.1]] for a in actions],
        "object_top3": [[["NoObject", 0.9], ["Mug", 0.05], ["Cup", 0.05]]] * n,
        "progress": [(t + 1) / n for t in range(n)],
    }  # fmt: skip


def test_prediction_file_errors_name_the_field(synth, tmp_path):
    (ep,) = dataset_episodes(str(synth), ["valid_seen"], max_episodes=1)
    record = _fake_record(ep)
    record["true_actions"] = ["MoveAhead_25"] * ep.num_steps
    path = write_predictions(
        tmp_path / "p.json", [record], data_source=str(synth), split="valid_seen", annotations="all"
    )
    with pytest.raises(PredictionsFormatError, match="true_actions.*another data source"):
        prediction_episodes(path)
    bad = dict(record, progress=[0.5])
    write_predictions(path, [bad], data_source=str(synth), split="valid_seen")
    with pytest.raises(PredictionsFormatError, match=r"episodes\[0\].progress"):
        read_predictions(path)
    path.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(PredictionsFormatError, match="format"):
        read_predictions(path)


def test_evaluate_saves_predictions_and_the_pages_show_them(synth, tmp_path, capsys):
    """`liam train` -> evaluate --save_predictions -> view --predictions --gif -> push --dry-run --gifs."""
    from liam_hf.commands.cli import main
    from liam_hf.training.trainer import train

    run = train(tiny_train_config(synth, tmp_path / "run", model={"use_map": True}, max_steps=2))
    ev, vw = tmp_path / "eval", tmp_path / "view"
    args = [
        "--model_path",
        str(run),
        "--data_source",
        str(synth),
        "--output_dir",
        str(ev),
        "--max_frames",
        "12",
    ]
    main(["evaluate", *args, "--splits", "valid_seen", "--max_train_episodes", "4", "--save_predictions"])
    results = json.loads((ev / "results.json").read_text())
    saved = read_predictions(ev / results["valid_seen"]["predictions_file"])
    records = saved["episodes"]
    assert len(records) == 4 and saved["split"] == "valid_seen" and saved["max_frames"] == 12
    # the saved predictions are the ones the metrics counted
    steps = [(p, t) for r in records for p, t in zip(r["actions"], r["true_actions"], strict=True)]
    assert sum(p == t for p, t in steps) / len(steps) == pytest.approx(results["valid_seen"]["accuracy"])
    assert all(
        len(r["action_top3"][0]) == 3 and 0 <= min(r["progress"]) <= max(r["progress"]) <= 1 for r in records
    )

    assert (
        main(
            [
                "view",
                "--predictions",
                str(ev / "predictions_valid_seen.json"),
                "--output_dir",
                str(vw),
                "--gif",
            ]
        )
        == 0
    )
    for record in records:
        (page_file,) = vw.glob(
            f"valid_seen__*{Path(record['trial']).name}__{record['annotation_index']}.html"
        )
        page = parse(page_file.read_text(encoding="utf-8"))
        n = len(record["actions"])
        assert [r["data-true-action"] for r in page.rows][:n] == record["true_actions"]
        assert [r["data-pred-action"] for r in page.rows][:n] == record["actions"]
        assert all(r["data-pred-action"] == "" for r in page.rows[n:])  # past the cap: no prediction
        data = page.payload()
        assert data["prediction"]["actions"] == record["actions"]
        assert data["prediction"]["action_top3"] == record["action_top3"]
        wrong = [t for t in range(n) if record["actions"][t] != record["true_actions"][t]]
        assert [t for t, c in enumerate(page.strip) if c["class"] == "bad"] == wrong
    gifs = sorted(vw.glob("*.gif"))
    assert len(gifs) == 4

    push_dir = tmp_path / "push"
    main(["push", "--model_path", str(run), "--repo_id", "u/tiny", "--dry-run", "--dry_run_dir",
          str(push_dir), "--gifs", str(gifs[0]), str(gifs[1])])  # fmt: skip
    card = (push_dir / "README.md").read_text()
    assert f"](media/{gifs[0].name})" in card and (push_dir / "media" / gifs[1].name).is_file()


def test_rollout_pages_show_the_agents_actions_and_failures(synth, tmp_path):
    from liam_hf.evaluation.rollout import EpisodeRecord, rollout_results, write_rollouts
    from liam_hf.viewer.sources import iter_rows, rollout_episodes

    row = next(iter_rows(str(synth), "valid_seen", annotations="first"))
    actions = ["MoveAhead_25", "RotateLeft_90", "MoveAhead_25", "PickupObject", "<<stop>>"]
    record = EpisodeRecord(
        trial_id=row["trial"], task_id=row["task_id"], task_type=row["task_type"], split="valid_seen",
        policy="random", expert_length=len(row["actions"]) - 1, actions=actions,
        objects=[None, None, None, "Vase", None],
        failures=[{"step": 2, "action": "MoveAhead_25", "object": None, "reason": "blocked"}],
        goal_conditions_met=0, goal_conditions_total=1, end="stop",
    )  # fmt: skip
    path = write_rollouts(rollout_results({"valid_seen": {"random": [record]}}), {}, tmp_path)
    (ep,) = rollout_episodes(path, str(synth))
    assert ep.actions == actions and ep.failures == {2: "blocked"} and ep.frames == []
    assert np.array_equal(ep.poses[3, :2], ep.poses[2, :2])  # a failed move leaves the agent where it was
    assert not np.array_equal(ep.poses[1, :2], ep.poses[0, :2])
    index = write_views([ep], tmp_path / "view")
    page = parse((tmp_path / "view" / f"{ep.key}.html").read_text(encoding="utf-8"))
    assert [r["data-true-action"] for r in page.rows] == actions
    assert [c["class"] for c in page.strip] == ["ok", "ok", "bad", "ok", "ok"]
    assert page.payload()["action_label"] == "agent's action"
    assert "success" in index.read_text() and ">no<" in index.read_text()


def test_view_refuses_bad_options_before_reading_anything(tmp_path, capsys):
    from liam_hf.commands.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["view", "--data_source", str(tmp_path / "absent"), "--jpeg_quality", "100"])
    assert exc.value.code == 2 and "jpeg_quality must be between 1 and 95" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["view", "--predictions", str(tmp_path / "none.json")])
    assert "predictions file not found" in capsys.readouterr().err


# --- Chromium -----------------------------------------------------------------------------------------


def _not_blank(png: bytes) -> bool:
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 200


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (Debian: apt-get install chromium)")
def test_page_opens_and_steps_in_headless_chromium(synth, tmp_path):
    (ep,) = dataset_episodes(str(synth), ["valid_seen"], max_episodes=1)
    write_views([ep], tmp_path)
    page = tmp_path / f"{ep.key}.html"
    with Chromium() as browser:
        seconds = browser.open(page)
        assert seconds < 10
        assert _not_blank(browser.screenshot())
        slider = "document.getElementById('slider')"
        assert browser.evaluate(f"{slider}.value") == "0"
        for _ in range(3):
            browser.press("ArrowRight", "ArrowRight", 39)
        browser.press("ArrowLeft", "ArrowLeft", 37)
        assert (
            browser.evaluate(f"{slider}.value") == "2"
            and browser.evaluate("document.body.dataset.step") == "2"
        )
        assert browser.evaluate("document.getElementById('true').textContent").startswith(ep.actions[2])
        shown = browser.evaluate("document.getElementById('frame').src")
        assert shown == parse(page.read_text()).payload()["frames"][2]
        # the page's decoder gives the maps the Python encoder quantised
        js_maps = browser.evaluate("Array.from(window.liamViewer.maps.slice(0, 200000))")
        from liam_hf.viewer.images import map_window

        top, left, side = map_window(ep.maps, ep.poses)
        want = quantize_maps(ep.maps[:, :, top : top + side, left : left + side]).ravel()[:200000]
        assert np.array_equal(np.asarray(js_maps, dtype=np.uint8), want)
        browser.press(" ", "Space", 32)
        assert browser.evaluate("window.liamViewer.playing()")
