"""Values that make no sense are refused when a config is read, naming the field and the range.

Issue 14 items 7 and 9: every numeric field of the `liam` configs, and LiamConfig's own fields (also when read
from a tampered model folder, whose missing or unexpected weights are errors too).
"""

from __future__ import annotations

import json

import pytest
from conftest import tiny_liam_config
from safetensors.torch import load_file, save_file

from liam_hf.commands.configs import DemoConfig, PushConfig
from liam_hf.config_files import ConfigError, load_config
from liam_hf.evaluation.config import EvalConfig, PredictConfig
from liam_hf.loading import CheckpointError, load_model
from liam_hf.training.config import TrainConfig

NAN, INF = float("nan"), float("inf")

TRAIN_CASES = [
    ("max_grad_norm", -1.0, "> 0"),
    ("max_grad_norm", 0.0, "> 0"),
    ("warmup_steps", -5, ">= 0"),
    ("save_total_limit", 0, ">= 1"),
    ("learning_rate", NAN, "finite number > 0"),
    ("learning_rate", -1e-3, "> 0"),
    ("learning_rate", INF, "finite"),
    ("min_learning_rate", -1.0, ">= 0"),
    ("min_learning_rate", 1.0, "min_learning_rate .* <= learning_rate"),
    ("weight_decay", -0.1, ">= 0"),
    ("weight_decay", NAN, "finite"),
    ("adam_beta1", 1.0, r"in \[0, 1\)"),
    ("adam_beta2", -0.5, r"in \[0, 1\)"),
    ("adam_epsilon", 0.0, "> 0"),
    ("batch_size", 0, ">= 1"),
    ("gradient_accumulation_steps", 0, ">= 1"),
    ("logging_steps", 0, ">= 1"),
    ("max_steps", 0, ">= 1"),
    ("num_epochs", -1, ">= 1"),
    ("max_episodes", 0, ">= 1"),
    ("max_frames", 0, ">= 1"),
    ("stop_after_steps", 0, ">= 1"),
    ("save_steps", -1, ">= 0"),
    ("num_workers", -2, ">= 0"),
    ("seed", -1, "in "),
    ("output_dir", "", "non-empty"),
    ("train_split", " ", "non-empty"),
    ("data_source", "", "non-empty"),
    ("init_from", "", "non-empty"),
    ("feature_cache", "", "non-empty"),
    ("resume", "", "non-empty"),
    ("map_object_classes", ["Apple", "Apple"], "duplicates"),
]


@pytest.mark.parametrize("field, value, match", TRAIN_CASES)
def test_train_config_ranges(field, value, match):
    with pytest.raises(ConfigError, match=f"{field}.*{match}" if field not in match else match):
        load_config(TrainConfig, overrides={"stage": "train", field: value})


@pytest.mark.parametrize(
    "cls, field, value, match",
    [
        (EvalConfig, "batch_size", 0, ">= 1"),
        (EvalConfig, "splits", [], "non-empty"),
        (EvalConfig, "splits", ["valid_seen", "valid_seen"], "duplicates"),
        (EvalConfig, "splits", [""], "non-empty"),
        (EvalConfig, "max_episodes", 0, ">= 1"),
        (EvalConfig, "max_train_episodes", -1, ">= 1"),
        (EvalConfig, "baseline_orders", [1, 0], ">= 1"),
        (EvalConfig, "max_frames", 0, ">= 1"),
        (EvalConfig, "pairs_per_batch", 1, ">= 2"),
        (EvalConfig, "episodes_per_batch", 0, ">= 2"),
        (EvalConfig, "matching_max_frames", 0, ">= 1"),
        (EvalConfig, "seed", -3, "in "),
        (EvalConfig, "output_dir", "", "non-empty"),
        (EvalConfig, "train_split", "", "non-empty"),
        (EvalConfig, "model_path", "", "non-empty"),
        (PredictConfig, "max_steps", 0, ">= 1"),
        (PredictConfig, "max_episodes", 0, ">= 1"),
        (PredictConfig, "split", "", "non-empty"),
        (PredictConfig, "output", "", "non-empty"),
        (DemoConfig, "num_train", 0, ">= 1"),
        (DemoConfig, "num_valid", 0, ">= 1"),
        (DemoConfig, "num_floor_plans", 0, ">= 1"),
        (DemoConfig, "train_steps", 0, ">= 1"),
        (DemoConfig, "image_action_steps", -1, ">= 1"),
        (DemoConfig, "triple_steps", 0, ">= 1"),
        (DemoConfig, "train_batch_size", 0, ">= 1"),
        (DemoConfig, "train_learning_rate", NAN, "finite number > 0"),
        (DemoConfig, "seed", -1, "in "),
        (DemoConfig, "out", "", "non-empty"),
        (PushConfig, "repo_id", "", "non-empty"),
        (PushConfig, "model_path", "", "non-empty"),
        (PushConfig, "dry_run_dir", "", "non-empty"),
        (PushConfig, "commit_message", " ", "non-empty"),
    ],
)
def test_command_config_ranges(cls, field, value, match):
    with pytest.raises(ConfigError, match=f"{field}.*{match}"):
        load_config(cls, overrides={field: value})


def test_a_range_error_in_a_file_names_the_field(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("stage: train\nmax_grad_norm: -1\n")
    with pytest.raises(ConfigError, match=r"max_grad_norm must be > 0, got -1"):
        load_config(TrainConfig, path)


def test_cli_splits_without_a_value_is_refused(capsys):
    from liam_hf.commands.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--model_path", "m", "--data_source", "d", "--splits"])
    assert exc.value.code == 2 and "splits must be non-empty" in capsys.readouterr().err


def test_defaults_and_shipped_values_pass():
    for cls in (TrainConfig, EvalConfig, PredictConfig, DemoConfig, PushConfig):
        load_config(cls)


# --- item 9: LiamConfig ranges and strict weights -----------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_hidden_layers", -1),
        ("num_hidden_layers", 0),
        ("num_attention_heads", 0),
        ("hidden_size", -32),
        ("intermediate_size", 0),
        ("dropout", 1.5),
        ("attention_dropout", -0.1),
        ("adapter_dropout", NAN),
        ("map_size", 0),
        ("max_position_embeddings", 0),
        ("temperature_init", 0.0),
        ("layer_norm_eps", -1e-5),
        ("object_loss_weight", -1.0),
        ("hidden_size", 32.5),
    ],
)
def test_liam_config_ranges(field, value):
    with pytest.raises(ValueError, match=field):
        tiny_liam_config(**{field: value})
    # a `model` override in a training config is checked when the config is read
    with pytest.raises(ConfigError, match=field):
        load_config(TrainConfig, overrides={"model": {field: value}})


@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    import torch
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("saved") / "model"
    LiamForActionPrediction(tiny_liam_config(use_map=False)).save_pretrained(folder)
    return folder


def _tampered(saved_model, tmp_path, edit_config=None, edit_weights=None):
    import shutil

    folder = tmp_path / "tampered"
    shutil.copytree(saved_model, folder)
    if edit_config:
        cfg = json.loads((folder / "config.json").read_text())
        (folder / "config.json").write_text(json.dumps(edit_config(cfg)))
    if edit_weights:
        tensors = load_file(str(folder / "model.safetensors"))
        save_file(edit_weights(tensors), str(folder / "model.safetensors"), metadata={"format": "pt"})
    return folder


def _drop_one(tensors):
    tensors.pop("layers.1.fc1.weight")
    return tensors


def _add_one(tensors):
    import torch

    tensors["planted.weight"] = torch.zeros(2)
    return tensors


@pytest.mark.parametrize(
    "edit_config, edit_weights, match",
    [
        (lambda c: {**c, "num_hidden_layers": -1}, None, "num_hidden_layers"),
        (lambda c: {**c, "num_hidden_layers": 1}, None, "unexpected keys"),
        (lambda c: {**c, "num_hidden_layers": 3}, None, "missing keys"),
        (None, _drop_one, "missing keys"),
        (None, _add_one, "unexpected keys.*planted.weight"),
    ],
)
def test_tampered_model_folder_is_an_error(saved_model, tmp_path, edit_config, edit_weights, match):
    folder = _tampered(saved_model, tmp_path, edit_config, edit_weights)
    with pytest.raises(CheckpointError, match=f"{folder.name}.*{match}"):
        load_model(str(folder))


def test_missing_weights_load_when_asked(saved_model, tmp_path):
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    folder = _tampered(saved_model, tmp_path, edit_weights=_drop_one)
    kind, _, _, _ = load_model(str(folder), allow_missing_weights=True)
    assert kind == "action"
    with pytest.raises(ValueError, match="missing keys"):
        LiamForActionPrediction.from_pretrained(folder)
    LiamForActionPrediction.from_pretrained(folder, allow_missing_weights=True)


def test_evaluate_refuses_a_tampered_model(saved_model, tmp_path, capsys):
    from liam_hf.commands.cli import main

    folder = _tampered(saved_model, tmp_path, edit_config=lambda c: {**c, "num_hidden_layers": -1})
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "evaluate",
                "--model_path",
                str(folder),
                "--data_source",
                str(tmp_path),
                "--output_dir",
                str(tmp_path / "e"),
            ]
        )
    assert exc.value.code == 2 and "num_hidden_layers" in capsys.readouterr().err
