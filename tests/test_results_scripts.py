"""The real-ALFRED scripts: every row's CPU recipe, and RESULTS.md as the committed results render it."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))

import alfred_no_pixels  # noqa: E402
import alfred_results_md  # noqa: E402


def _uses_map(config_file: str) -> bool:
    """The row's resolved use_map: its config over its base, over LiamConfig's default."""
    from liam_hf.modeling.configuration_liam import LiamConfig

    from liam_hf.config_files import load_config
    from liam_hf.training.config import TrainConfig

    model = load_config(TrainConfig, ROOT / "configs" / config_file).model
    return bool(model.get("use_map", LiamConfig().use_map))


def test_exactly_the_rows_with_a_map_take_the_shorter_cpu_recipe() -> None:
    for row, config_file in alfred_no_pixels.ROWS.items():
        steps = alfred_no_pixels.cpu_recipe(row)["max_steps"]
        expected = alfred_no_pixels.MAP_ROW_STEPS if _uses_map(config_file) else 1500
        assert steps == expected, row


def test_train_config_applies_the_rows_recipe_and_the_step_override() -> None:
    def args(**kw: object) -> argparse.Namespace:
        base = dict(
            recipe="cpu",
            data_source="/data",
            out="/runs",
            tag=None,
            num_epochs=None,
            max_steps=None,
            pretrained=None,
            max_episodes=None,
        )
        return argparse.Namespace(**{**base, **kw})

    cfg = alfred_no_pixels.train_config("lang_actions_map", args(), seed=0)
    assert (cfg.max_steps, cfg.model["hidden_size"]) == (alfred_no_pixels.MAP_ROW_STEPS, 128)
    assert alfred_no_pixels.train_config("lang_actions", args(), seed=0).max_steps == 1500
    variant = alfred_no_pixels.train_config("lang_actions", args(max_steps=360, tag="360steps"), seed=1)
    assert variant.max_steps == 360 and variant.output_dir == "/runs/lang_actions@360steps-seed1"


def test_modalities_are_compared_only_between_rows_trained_for_the_same_steps() -> None:
    notes = {
        "lang_actions": {"max_steps": 1500},
        "lang_actions@360steps": {"max_steps": 360},
        "lang_actions@360steps-seed1": {"max_steps": 360},
        "lang_actions_map": {"max_steps": 360},
        "actions_only": {"max_steps": 1500},
    }
    pairs = alfred_results_md.comparable_pairs("lang_actions", "lang_actions_map", notes)
    assert pairs == [("lang_actions@360steps", "lang_actions_map")]
    assert alfred_results_md.comparable_pairs("actions_only", "lang_actions", notes) == [
        ("actions_only", "lang_actions")
    ]
    assert alfred_results_md.comparable_pairs("lang_actions_map", "lang_actions_map_objects", notes) == []


def test_results_md_is_what_the_committed_results_render() -> None:
    results_path = ROOT / "results" / "alfred_no_pixels.json"
    results = json.loads(results_path.read_text())
    notes = json.loads(results_path.with_name(results_path.stem + "_runs.json").read_text())
    build = json.loads(results_path.with_name("text_cache_build.json").read_text())
    rendered = alfred_results_md.render(results, notes, build)
    assert rendered == (ROOT / "RESULTS.md").read_text(), (
        "RESULTS.md differs from `python scripts/alfred_results_md.py`: regenerate it, never edit it by hand"
    )


def test_readme_demo_section_is_what_the_committed_demo_run_renders() -> None:
    import demo_readme

    readme = (ROOT / "README.md").read_text()
    start = readme.index(demo_readme.SECTION_START) + len(demo_readme.SECTION_START)
    body = readme[start : readme.index(demo_readme.SECTION_END, start)]
    assert body == demo_readme.render_section(), (
        "README's demo section differs from `python scripts/demo_readme.py`: regenerate it from results/demo/"
    )


def test_demo_seeds_table_has_a_row_per_seed_then_the_mean_and_the_smallest_margin() -> None:
    import demo_seeds

    def result(acc: float, margin: float) -> dict:
        margins = {"accuracy": margin, "macro_f1": 2 * margin}
        split = {"accuracy": acc, "macro_f1": acc - 20, "margin": margins}
        return {"valid_seen": split, "valid_unseen": split}

    table = demo_seeds.spread_markdown({0: result(77.0, 1.5), 1: result(75.0, -0.5)}).splitlines()
    assert table[2] == "| 0 | 77.00 (+1.50) | 57.00 (+3.00) | 77.00 (+1.50) | 57.00 (+3.00) |"
    assert table[4] == "| mean | 76.00 (+0.50) | 56.00 (+1.00) | 76.00 (+0.50) | 56.00 (+1.00) |"
    assert table[5] == "| smallest margin | (-0.50) | (-1.00) | (-0.50) | (-1.00) |"


def test_demo_seeds_needs_a_finished_demo(tmp_path) -> None:
    import demo_seeds
    import pytest

    with pytest.raises(SystemExit, match="no pretrain_triple/ model"):
        demo_seeds.main(["--demo_out", str(tmp_path), "--seeds", "0"])


def test_demo_readme_renders_the_seed_table_only_where_demo_seeds_ran(tmp_path) -> None:
    import demo_readme

    assert demo_readme._seeds(tmp_path) == []
    split = {"accuracy": 77.0, "macro_f1": 60.0, "margin": {"accuracy": 0.5, "macro_f1": 9.0}}
    behind = dict(split, margin={"accuracy": -0.2, "macro_f1": 5.0})
    seeds = {
        "0": {"valid_seen": split, "valid_unseen": split},
        "1": {"valid_seen": split, "valid_unseen": behind},
    }
    (tmp_path / "seeds.json").write_text(json.dumps(seeds))
    (tmp_path / "seeds.md").write_text("| seed | table |\n")
    text, table = demo_readme._seeds(tmp_path)
    assert "--seeds 0 1`" in text and "1 of the 2 seeds leads the best" in text.replace("\n", " ")
    assert table == "| seed | table |"


def test_demo_readme_renders_the_changes_table_only_where_the_run_has_it() -> None:
    import demo_readme

    from liam_hf.evaluation.metrics import action_metrics, change_accuracies
    from liam_hf.evaluation.report import results_table

    truth, pred = [0, 0, 1], [0, 1, 1]
    m = action_metrics(truth, pred)
    m["baselines"] = {}
    assert demo_readme._changes(results_table({"valid_seen": m, "valid_unseen": m})) == []
    m.update(change_accuracies(truth, pred, [True, False, True]))
    note, table = demo_readme._changes(results_table({"valid_seen": m, "valid_unseen": m}))
    assert note.startswith("Accuracy (%) at the expert's changes of action") and "\n\n" not in note
    assert table.splitlines()[2] == "| LIAM | 100.00 | 0.00 | 100.00 | 0.00 |"


def test_demo_seeds_hides_the_libraries_bars_as_liam_does(monkeypatch, tmp_path) -> None:
    import demo_seeds

    calls = []
    monkeypatch.setattr(demo_seeds, "quiet_library_bars", calls.append)

    def stop(cfg, seed):
        raise RuntimeError("stop before training")

    monkeypatch.setattr(demo_seeds, "seed_results", stop)
    with pytest.raises(RuntimeError, match="stop before training"):
        demo_seeds.main(["--demo_out", str(tmp_path), "--seeds", "0"])
    assert calls == [False]  # its log held datasets' "Generating train split" frames before


def test_instruction_probe_swaps_whole_direction_words_keeping_capitals() -> None:
    import instruction_probe

    swap = instruction_probe.swap_directions
    assert swap("Turn Left and go right.") == "Turn Right and go left."
    assert swap("Head to the sofa on your left.") == "Head to the sofa on your right."
    assert swap("The leftover bread, rightly.") == "The leftover bread, rightly."


def test_instruction_probe_moves_only_a_model_that_reads_language(tmp_path_factory) -> None:
    import instruction_probe
    import torch
    from conftest import tiny_liam_config
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction
    from liam_hf.processing.processing_liam import LiamProcessor
    from training_utils import synthetic_root

    from liam_hf import hub
    from liam_hf.data.rows import load_rows

    data = synthetic_root(tmp_path_factory)

    def probe(use_language: bool) -> dict:
        torch.manual_seed(0)
        model = LiamForActionPrediction(tiny_liam_config(use_map=False, use_language=use_language))
        processor = LiamProcessor.from_config(model.config)
        folder = hub.save_model_folder(model, processor, tmp_path_factory.mktemp("model"))
        return instruction_probe.probe(str(folder), str(data), "train")

    blind, reading = probe(use_language=False), probe(use_language=True)
    rows = instruction_probe.turn_episodes(load_rows(str(data), "train", annotations="first"))
    assert blind["episodes"] == reading["episodes"] == len(rows) > 0
    assert 0.0 <= blind["first_step_accuracy"] <= 1.0
    assert blind["follows_swap"] == 0.0 and blind["probability_shift"] == 0.0
    assert reading["probability_shift"] != 0.0  # the swapped words reach a model that reads them
    assert -1.0 <= reading["sentence_cosine"] < 1.0
    assert 0.0 <= reading["readout_follows_swap"] <= reading["readout_accuracy"] <= 1.0


def _readout_rows(n: int) -> list[dict]:
    names = ["table", "sofa", "sink", "desk", "bed"]
    return [
        {
            "actions": ["RotateLeft_90" if i % 2 else "RotateRight_90", "MoveAhead_25"],
            "instructions": [f"Turn {'left' if i % 2 else 'right'} and go to the {names[i % 5]}.", "Stop."],
        }
        for i in range(n)
    ]


class _WordFeatures:
    """A stand-in text tower: features count chosen words of each sentence (processor and model at once)."""

    def __init__(self, words: list[str]) -> None:
        self.words = words

    def encode_text(self, sentences: list[str]) -> list[str]:
        return sentences

    def get_text_features(self, sentences: list[str]):
        import torch

        rows = [[float(s.lower().rstrip(".").split().count(w)) for w in self.words] for s in sentences]
        return torch.tensor(rows)


def test_instruction_probe_readout_follows_the_swap_only_where_the_features_hold_the_direction() -> None:
    import instruction_probe

    fit, rows = _readout_rows(40), _readout_rows(12)

    def readout(words: list[str]) -> dict:
        tower = _WordFeatures(words)
        features = instruction_probe._first_sentence_features  # what probe() hands the readout
        fit_features, row_features = features(tower, tower, fit), features(tower, tower, rows)
        return instruction_probe.text_readout(fit_features, fit, row_features, rows)

    reads = readout(["left", "right", "table", "sofa"])
    assert reads == {"readout_accuracy": 1.0, "readout_follows_swap": 1.0}
    blind = readout(["table", "sofa", "sink"])  # no direction word in the features
    assert blind["readout_follows_swap"] == 0.0


def test_demo_readme_renders_the_instruction_probe_only_where_it_ran(tmp_path) -> None:
    import demo_readme

    assert demo_readme._probe(tmp_path) == []
    probe = {"split": "valid_unseen", "episodes": 20, "first_step_accuracy": 0.25, "follows_swap": 0.0}
    (tmp_path / demo_readme.PROBE_FILE).write_text(json.dumps({**probe, "sentence_cosine": 0.977}))
    (text,) = demo_readme._probe(tmp_path)
    text = text.replace("\n", " ")
    assert "of the 20 valid_unseen episodes" in text and "right in 25.0%" in text
    assert "other way in 0.0%: it does not follow" in text and "cosine 0.977" in text
    assert "readout" not in text  # a probe file from before the readout existed
    readout = {"readout_accuracy": 0.9, "readout_follows_swap": 0.65}
    (tmp_path / demo_readme.PROBE_FILE).write_text(json.dumps({**probe, "sentence_cosine": 0.977, **readout}))
    text = demo_readme._probe(tmp_path)[0].replace("\n", " ")
    assert "names the turn in 90.0%" in text and "other way with the swapped words in 65.0%" in text
    assert "which has not learned to use it" in text
