"""The `liam` command: --help of every subcommand, options mapping to config fields, clear errors."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from conftest import Terminal
from training_utils import REPO, TINY_MODEL, synthetic_root

from liam_hf.commands.cli import COMMANDS, build_parser, config_from_args, main
from liam_hf.training.config import TrainConfig


@pytest.mark.parametrize("command", list(COMMANDS))
def test_help_of_every_subcommand(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert f"liam {command}" in text and "--config" in text
    # the description says what the command does once: its help line, then its config's details
    summary = " ".join(COMMANDS[command][0].__doc__.split("\n\n")[0].split())
    assert " ".join(text.split()).count(f"liam {command}:") == 1 and summary not in " ".join(text.split())


def test_console_script_help():
    proc = subprocess.run(
        [sys.executable, "-m", "liam_hf.commands.cli", "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0
    for command in COMMANDS:
        assert command in proc.stdout


def test_every_option_is_a_config_field():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, (cls, _) in COMMANDS.items():
        fields = {f.name for f in dataclasses.fields(cls)}
        dests = {a.dest for a in sub.choices[name]._actions if a.dest not in ("help", "config")}
        assert dests <= fields, (name, dests - fields)
        assert fields - dests <= {"stage"}, (name, fields - dests)  # stage is --stage or implied


def test_options_override_the_config_file(tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("batch_size: 4\nlearning_rate: 0.01\nmodel:\n  use_map: false\n")
    ns = build_parser().parse_args(
        [
            "pretrain",
            "--stage",
            "triple",
            "--config",
            str(cfg_file),
            "--batch_size",
            "2",
            "--model",
            "hidden_size=64",
            "--resume",
            "--max_frames",
            "none",
            "--map_object_classes",
            "Apple",
            "Mug",
            "--no-progress_bar",
        ]
    )
    cfg = config_from_args(ns)
    assert isinstance(cfg, TrainConfig)
    assert (cfg.stage, cfg.batch_size, cfg.learning_rate) == ("triple", 2, 0.01)
    assert cfg.model == {"use_map": False, "hidden_size": 64}
    assert cfg.resume == "latest" and cfg.max_frames is None and cfg.progress_bar is False
    assert cfg.map_object_classes == ["Apple", "Mug"]
    cfg = config_from_args(
        build_parser().parse_args(["evaluate", "--splits", "valid_seen", "--batch_size", "3"])
    )
    assert cfg.splits == ["valid_seen"] and cfg.batch_size == 3


def test_the_larger_demo_config_scales_the_demo_and_nothing_else():
    """configs/demo_large.yaml: 2x the trials and floor plans, 3x the steps of each stage, else demo.yaml."""
    from liam_hf.commands.configs import DemoConfig

    def demo(name: str) -> DemoConfig:
        cfg = config_from_args(build_parser().parse_args(["demo", "--config", str(REPO / "configs" / name)]))
        assert isinstance(cfg, DemoConfig)
        return cfg

    small, large = dataclasses.asdict(demo("demo.yaml")), dataclasses.asdict(demo("demo_large.yaml"))
    scaled = {
        "num_train": 2,
        "num_floor_plans": 2,
        "image_action_steps": 3,
        "triple_steps": 3,
        "train_steps": 3,
    }
    assert {k: large[k] / small[k] for k in scaled} == scaled
    unchanged = set(small) - set(scaled) - {"out"}
    assert {k: large[k] for k in unchanged} == {k: small[k] for k in unchanged}


def test_bad_config_exits_before_running(tmp_path, capsys):
    cfg_file = tmp_path / "bad.yaml"
    cfg_file.write_text("batch_size: 4\nlearning_rat: 0.01\n")
    with pytest.raises(SystemExit) as exc:
        main(["train", "--config", str(cfg_file)])
    assert exc.value.code == 2
    assert "unknown key(s) ['learning_rat']" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["train", "--model", "use_map=maybe", "--data_source", "x"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(["train", "--batch_size", "two"])


def test_train_cli_errors_are_reported_cleanly(tmp_path, capsys):
    """A run-time check (here: a dataset path that does not exist) exits with status 2 and one message."""
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "train",
                "--data_source",
                str(tmp_path / "nowhere"),
                "--output_dir",
                str(tmp_path / "o"),
                "--model",
                f"clip_model_config={json.dumps(TINY_MODEL['clip_model_config'])}",
            ]
        )
    assert exc.value.code == 2
    assert "nowhere" in capsys.readouterr().err


@pytest.fixture(scope="session")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


def test_train_evaluate_predict_push_through_the_cli(synth, tmp_path, capsys, monkeypatch):
    """`liam train` -> evaluate (results.json, table, PNG) -> predict (JSON per task id) -> push --dry-run."""
    cfg_file = tmp_path / "tiny.json"
    cfg_file.write_text(
        json.dumps(
            {
                "data_source": str(synth),
                "model": {**TINY_MODEL, "use_map": True},
                "max_frames": 8,
                "log_with": "tensorboard",
                "progress_bar": False,
                "save_steps": 1,
                "batch_size": 2,
                "max_steps": 2,
            }
        )
    )
    out = tmp_path / "run"
    assert main(["train", "--config", str(cfg_file), "--output_dir", str(out)]) == 0
    assert list((out / "logs").rglob("events.out.tfevents*")), "no TensorBoard events"
    ev = tmp_path / "eval"
    assert (
        main(
            [
                "evaluate",
                "--model_path",
                str(out),
                "--data_source",
                str(synth),
                "--output_dir",
                str(ev),
                "--max_frames",
                "8",
                "--max_train_episodes",
                "12",
            ]
        )
        == 0
    )
    results = json.loads((ev / "results.json").read_text())
    for split in ("valid_seen", "valid_unseen"):
        assert set(results[split]) >= {"accuracy", "macro_f1", "per_class", "baselines"}
        assert set(results[split]["baselines"]) == {"previous_action", "last_3_actions", "last_5_actions"}
        r = results[split]
        assert r["change_steps"] + r["continuation_steps"] == r["num_steps"]
        assert r["baselines"]["last_3_actions"]["change_steps"] == r["change_steps"]
        assert (ev / f"confusion_{split}.png").exists()
    shown = capsys.readouterr()
    # progress_bar is on by default, and draws only on a terminal: captured stderr holds no bar
    assert "| LIAM |" in shown.out and "teacher-forced" not in shown.err
    pred = tmp_path / "pred.json"
    for flags in ([], ["--no-progress_bar"]):  # on a terminal: the bar by default, none when turned off
        monkeypatch.setattr(sys, "stderr", Terminal())
        argv = ["predict", "--model_path", str(out), "--data_source", str(synth), "--split", "valid_seen"]
        assert main([*argv, "--max_steps", "5", "--output", str(pred), *flags]) == 0
        assert ("predict valid_seen: 100%" in sys.stderr.getvalue()) == (not flags), flags
    monkeypatch.undo()
    actions = json.loads(pred.read_text())
    assert len(actions) == 4 and all(1 <= len(a) <= 5 for a in actions.values())
    push_dir = tmp_path / "push"
    main(
        [
            "push",
            "--model_path",
            str(out),
            "--repo_id",
            "user/liam-tiny",
            "--results",
            str(ev / "results.json"),
            "--dry-run",
            "--dry_run_dir",
            str(push_dir),
        ]
    )
    card = (push_dir / "README.md").read_text()
    assert "previous_action" in card and "model.safetensors" in {p.name for p in push_dir.iterdir()}
    assert card.count("## Results") == 1  # the evaluation's table (with baselines), once


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    """`liam demo` on a fresh folder.

    Offline, <= 10 minutes, and the trained model beats every action-history baseline (accuracy and macro-F1)
    on the synthetic validation splits.
    """
    import time

    start = time.perf_counter()
    assert (
        main(
            [
                "demo",
                "--config",
                str(REPO / "configs" / "demo.yaml"),
                "--out",
                str(tmp_path / "demo"),
                "--no-progress_bar",
            ]
        )
        == 0
    )
    wall = time.perf_counter() - start
    summary = json.loads((tmp_path / "demo" / "results" / "demo_summary.json").read_text())
    printed = capsys.readouterr().out
    assert "| LIAM |" in printed and "previous_action" in printed
    assert "Closed loop" in printed and summary["closed_loop_valid_unseen"]["expert"]["success_rate"] == 1.0
    assert summary["beats_every_baseline"]["valid_seen"], summary
    trained = json.loads((tmp_path / "demo" / "train" / "training_config.json").read_text())
    assert trained["group_by_length"] is True
    m = summary["matching_valid_seen"]
    assert m["image-action"]["i2a_accuracy"] > m["zero-shot"]["i2a_accuracy"] + 0.2
    assert m["triple"]["t2i_accuracy"] > m["zero-shot"]["t2i_accuracy"]
    assert wall < 600, f"demo took {wall:.0f} s"


def test_help_imports_no_heavy_package():
    """`liam --help` and a subcommand's parser must not import torch, transformers, open_clip or datasets."""
    code = (
        "import sys; from liam_hf.commands.cli import build_parser; build_parser().format_help(); "
        "print(sorted(m for m in ('torch', 'transformers', 'open_clip', 'datasets') if m in sys.modules))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == "[]", proc.stdout


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        # a shipped config used as the README shows it, without data: one line saying what to pass
        (
            ["pretrain", "--stage", "image-action", "--config", "configs/pretrain_image_action_vitb32.yaml"],
            "--data_source",
        ),
        # a data_source that is neither a local folder nor a reachable Hub dataset (tests run offline)
        (
            [
                "train",
                "--config",
                "configs/train_annotations_only.yaml",
                "--data_source",
                "no_such_org/no_such_data",
            ],
            "no_such_org/no_such_data",
        ),
    ],
)
def test_first_run_without_data_is_one_clear_line(argv, expected):
    proc = subprocess.run(
        [sys.executable, "-m", "liam_hf.commands.cli", *argv],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        check=False,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"},
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and expected in proc.stderr, proc.stderr[-2000:]


def test_shipped_configs_assume_no_data_location():
    for path in sorted((REPO / "configs").glob("*.yaml")):
        text = path.read_text(encoding="utf-8")
        assert "shared/" not in text and "data_source: data/" not in text, (
            f"{path.name} assumes where data sits"
        )


def test_log_level_shows_the_packages_info_lines(capsys):
    import logging

    with pytest.raises(SystemExit):
        main(["--log_level", "info", "push"])  # fails on the missing model_path, after logging is set up
    assert logging.getLogger("liam_hf").getEffectiveLevel() == logging.INFO
    logging.getLogger("liam_hf.training.trainer").info("resumed from checkpoint-4")
    assert "resumed from checkpoint-4" in capsys.readouterr().err


def test_evaluate_an_image_model_on_frameless_data_fails_before_work(tmp_path, capsys):
    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction
    from liam_hf.processing.processing_liam import LiamProcessor
    from training_utils import REAL_ALFRED

    model = LiamForActionPrediction(LiamConfig(**TINY_MODEL))  # reads frames (use_images=True)
    model.save_pretrained(tmp_path / "model")
    LiamProcessor.from_config(model.config).save_pretrained(tmp_path / "model")
    argv = ["evaluate", "--model_path", str(tmp_path / "model"), "--data_source", str(REAL_ALFRED)]
    argv += ["--splits", "valid_seen", "--max_episodes", "2", "--output_dir", str(tmp_path / "eval")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "fewer frames than actions" in err and "use_images=false" in err, err
    assert not (tmp_path / "eval").exists()  # refused before any computation


def test_library_bars_follow_the_progress_bar_option(monkeypatch):
    import io

    import datasets
    import huggingface_hub
    from transformers.utils import logging as transformers_logging

    from liam_hf.commands import cli

    for name in cli.LIBRARY_BAR_VARIABLES:
        monkeypatch.setenv(name, "0")  # restored at teardown, whatever the function writes

    def enable() -> None:
        huggingface_hub.utils.enable_progress_bars()
        datasets.enable_progress_bars()
        transformers_logging.enable_progress_bar()

    def shown() -> tuple[bool, bool]:
        return datasets.is_progress_bar_enabled(), transformers_logging.is_progress_bar_enabled()

    before = (shown(), huggingface_hub.utils.are_progress_bars_disabled())
    try:
        enable()
        assert not cli.quiet_library_bars(True, Terminal()) and shown() == (True, True)
        assert cli.quiet_library_bars(True, io.StringIO()) and shown() == (False, False)
        assert all(os.environ[name] == "1" for name in cli.LIBRARY_BAR_VARIABLES)
        enable()
        assert cli.quiet_library_bars(False, Terminal()) and shown() == (False, False)
    finally:
        enable()
        (datasets_on, transformers_on), hub_off = before
        if hub_off:
            huggingface_hub.utils.disable_progress_bars()
        if not datasets_on:
            datasets.disable_progress_bars()
        if not transformers_on:
            transformers_logging.disable_progress_bar()


def test_main_applies_the_progress_bar_option_to_the_libraries(monkeypatch, tmp_path):
    from liam_hf.commands import cli

    seen = []
    monkeypatch.setattr(cli, "quiet_library_bars", lambda progress_bar: seen.append(progress_bar))
    monkeypatch.setattr(cli, "run_command", lambda command, cfg: None)
    assert cli.main(["demo", "--out", str(tmp_path / "demo"), "--no-progress_bar"]) == 0
    assert cli.main(["demo", "--out", str(tmp_path / "demo")]) == 0
    assert seen == [False, True]
