"""The vocabularies live in the config (saved in config.json) and the processor.

Counts and special ids come from the names, and a config, processor or checkpoint that disagrees fails at
load, naming what.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.modeling.vocabulary_liam import ACTIONS, OBJECTS
from liam_hf.processing.processing_liam import LiamProcessor

from liam_hf.agent import LiamAgent
from liam_hf.loading import load_model

SHORT_ACTIONS = ["MoveAhead_25", "RotateLeft_90", "PickupObject", "<<stop>>", "<<pad>>"]


def test_counts_and_special_ids_come_from_the_names():
    config = tiny_liam_config()
    assert config.action_names == list(ACTIONS) and config.object_names == list(OBJECTS)
    assert (config.num_actions, config.num_real_actions, config.num_objects) == (14, 13, 82)
    assert (config.stop_action_id, config.pad_action_id, config.no_object_id) == (12, 13, 0)
    assert config.interaction_action_ids == (5, 6, 7, 8, 9, 10, 11)
    assert config.id2label == dict(enumerate(ACTIONS)) and config.label2id["<<pad>>"] == 13
    small = tiny_liam_config(action_names=SHORT_ACTIONS)
    assert (small.num_actions, small.stop_action_id, small.pad_action_id) == (5, 3, 4)
    assert small.interaction_action_ids == (2,) and small.id2label[0] == "MoveAhead_25"


def test_a_custom_vocabulary_runs_end_to_end():
    config = tiny_liam_config(action_names=SHORT_ACTIONS, object_names=["NoObject", "Apple"], use_map=False)
    model = LiamForActionPrediction(config).eval()
    processor = LiamProcessor.from_config(config)
    batch = processor(
        instructions=["pick up the apple"],
        frames=[[torch.zeros(40, 40, 3, dtype=torch.uint8).numpy()] * 3],
        actions=[["MoveAhead", "PickupObject", "<<stop>>"]],
        objects=[[None, "Apple", None]],
    )
    assert batch["action_ids"].tolist() == [[0, 2, 3]]
    out = model(**batch)
    assert out.action_logits.shape == (1, 3, 5) and out.object_logits.shape == (1, 3, 2)
    assert out.loss_counts["object"].item() == 1  # only the PickupObject step carries an object
    with pytest.raises(ValueError, match="unknown action 'LookDown'"):
        processor(actions=[["LookDown"]])


@pytest.mark.parametrize(
    "names, message",
    [
        (["MoveAhead_25", "<<pad>>", "<<stop>>"], "must end with '<<stop>>', then '<<pad>>'"),
        (["MoveAhead_25", "MoveAhead_25", "<<stop>>", "<<pad>>"], "distinct"),
    ],
)
def test_bad_action_vocabularies_are_refused(names, message):
    with pytest.raises(ValueError, match=message):
        tiny_liam_config(action_names=names)
    with pytest.raises(ValueError, match=message):
        LiamProcessor(action_names=names)


def test_a_config_that_disagrees_with_its_own_names_fails_at_load(tmp_path):
    tiny_liam_config().save_pretrained(tmp_path)
    raw = json.loads((tmp_path / "config.json").read_text())
    assert raw["id2label"]["12"] == "<<stop>>" and "num_actions" not in raw
    for key, value, message in (
        ("num_actions", 15, "num_actions disagrees"),  # a count of an older config
        ("id2label", {"0": "LookDown_15"}, "id2label .* disagrees with action_names"),
    ):
        bad = {**raw, key: value}
        (tmp_path / "config.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=message):
            type(tiny_liam_config()).from_pretrained(tmp_path)


def test_processor_and_model_must_agree(tmp_path):
    config = tiny_liam_config(use_map=False)
    model = LiamForActionPrediction(config)
    wrong = LiamProcessor.from_config(tiny_liam_config(use_map=False, action_names=SHORT_ACTIONS))
    with pytest.raises(ValueError, match="action_names: processor"):
        wrong.check_config(config)
    with pytest.raises(ValueError, match="action_names: processor"):
        LiamAgent(model, wrong)
    # a saved folder whose processor disagrees is refused when loaded
    model.save_pretrained(tmp_path)
    wrong.save_pretrained(tmp_path)
    assert LiamProcessor.from_pretrained(tmp_path).action_names == SHORT_ACTIONS  # the vocabulary is saved
    with pytest.raises(ValueError, match="the processor does not match the model"):
        load_model(str(tmp_path))


def test_a_checkpoint_with_another_vocabulary_size_fails_at_load(tmp_path):
    LiamForActionPrediction(tiny_liam_config(use_map=False, action_names=SHORT_ACTIONS)).save_pretrained(
        tmp_path
    )
    raw = json.loads((tmp_path / "config.json").read_text())
    raw["action_names"] = list(ACTIONS)
    raw.pop("id2label"), raw.pop("label2id")
    (tmp_path / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="14 action_names.* not the ones the weights were trained with"):
        LiamForActionPrediction.from_pretrained(tmp_path)
