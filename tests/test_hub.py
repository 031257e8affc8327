"""Hub plumbing: the saved folder, Auto* loading, the model card and the push payload.

The folder holds safetensors, auto_map and remote code; HfApi is intercepted: there is no network.
"""

from __future__ import annotations

import filecmp
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from liam_hf.modeling.configuration_liam import LiamConfig
from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
from liam_hf.processing.processing_liam import LiamProcessor

from liam_hf import hub

hub.register_auto_classes()  # what the first use of a liam_hf class does

REPO = Path(__file__).resolve().parents[1]

#: A tiny open_clip config: vision width a multiple of head_width (64), text vocabulary the real one.
TINY_CLIP = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


def tiny_config(**overrides) -> LiamConfig:
    kwargs = {
        "clip_model_name": "ViT-B-32",
        "clip_model_config": TINY_CLIP,
        "hidden_size": 32,
        "num_attention_heads": 2,
        "intermediate_size": 32,
        "adapter_hidden_size": 16,
        "max_position_embeddings": 256,
        "map_channels": 4,
    }
    kwargs.update(overrides)
    return LiamConfig(**kwargs)


def tiny_episodes(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "instructions": [
            ["Put the apple in the fridge.", "Turn left.", "Pick up the apple!"],
            "Go to the sink.",
        ],
        "frames": [
            [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)],
            [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(2)],
        ],
        "actions": [["MoveAhead", "PickupObject", "<<stop>>"], ["RotateLeft", "<<stop>>"]],
        "objects": [[None, "Apple", None], [None, None]],
        "maps": [
            rng.random((3, 4, 120, 120), dtype=np.float32),
            rng.random((2, 4, 120, 120), dtype=np.float32),
        ],
    }


@pytest.fixture(scope="module")
def tiny_model() -> LiamForActionPrediction:
    torch.manual_seed(0)
    return LiamForActionPrediction(tiny_config()).eval()


@pytest.fixture(scope="module")
def tiny_processor(tiny_model) -> LiamProcessor:
    return LiamProcessor.from_config(tiny_model.config)


@pytest.fixture(scope="module")
def saved(tmp_path_factory, tiny_model, tiny_processor) -> Path:
    return hub.save_model_folder(tiny_model, tiny_processor, tmp_path_factory.mktemp("liam") / "model")


def _logits(model, processor, episodes=None) -> torch.Tensor:
    with torch.no_grad():
        return model(**processor(**(episodes or tiny_episodes()))).action_logits


def test_processor_matches_the_model_config(tiny_model, tiny_processor):
    cfg = tiny_model.config
    assert tiny_processor.image_size == cfg.image_size == 32
    tiny_processor.check_config(cfg)
    assert tiny_processor.context_length == cfg.context_length
    assert tiny_processor.language_granularity == cfg.language_granularity
    assert tiny_processor.map_channels == cfg.map_channels


def test_saved_folder_has_weights_auto_map_and_remote_code(saved):
    names = set(os.listdir(saved))
    assert {
        "model.safetensors",
        "config.json",
        "processor_config.json",
        "README.md",
        "tokenizer.json",
    } <= names
    assert not any(n.endswith((".bin", ".pt", ".pth")) for n in names)  # safetensors only
    config = json.loads((saved / "config.json").read_text())
    assert config["model_type"] == "liam"
    assert config["auto_map"] == hub.MODEL_AUTO_MAP
    assert config["clip_model_config"]["vision_cfg"]["width"] == 64  # the architecture rebuilds offline
    processor_config = json.loads((saved / "processor_config.json").read_text())
    assert processor_config["auto_map"] == hub.PROCESSOR_AUTO_MAP
    sources = {
        "configuration_liam.py": REPO / "modeling" / "configuration_liam.py",
        "modeling_liam.py": REPO / "modeling" / "modeling_liam.py",
        "processing_liam.py": REPO / "processing" / "processing_liam.py",
    }
    for name, source in sources.items():
        assert filecmp.cmp(saved / name, source, shallow=False), name


def test_auto_classes_load_the_saved_folder(saved, tiny_model, tiny_processor):
    from transformers import AutoConfig, AutoModel, AutoProcessor

    assert isinstance(AutoConfig.from_pretrained(saved), LiamConfig)
    model = AutoModel.from_pretrained(saved).eval()
    processor = AutoProcessor.from_pretrained(saved)
    assert type(model) is LiamForActionPrediction and type(processor) is LiamProcessor
    a, b = tiny_processor(**tiny_episodes()), processor(**tiny_episodes())
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    torch.testing.assert_close(
        _logits(model, processor), _logits(tiny_model, tiny_processor), rtol=0, atol=1e-6
    )


def test_text_path_survives_save_and_load(saved, tiny_model, tiny_processor):
    """open_clip's non-persistent buffers (the causal attention mask) must be rebuilt after loading."""
    from transformers import AutoModel

    model = AutoModel.from_pretrained(saved).eval()
    ids = tiny_processor.encode_text(["pick up the apple", "turn left and walk to the sink"])
    with torch.no_grad():
        torch.testing.assert_close(
            model.get_text_features(ids), tiny_model.get_text_features(ids), rtol=0, atol=1e-6
        )


def test_pretraining_model_round_trips(tmp_path, tiny_processor):
    from transformers import AutoModelForPreTraining

    torch.manual_seed(1)
    model = LiamForContrastivePretraining(tiny_config()).eval()
    folder = hub.save_model_folder(model, tiny_processor, tmp_path / "pre")
    assert json.loads((folder / "config.json").read_text())["auto_map"] == hub.MODEL_AUTO_MAP
    card = (folder / "README.md").read_text()
    assert "AutoModelForPreTraining.from_pretrained" in card and "contrastive pre-training checkpoint" in card
    loaded = AutoModelForPreTraining.from_pretrained(folder).eval()
    assert type(loaded) is LiamForContrastivePretraining
    state, loaded_state = model.state_dict(), loaded.state_dict()
    assert state.keys() == loaded_state.keys()
    assert all(torch.equal(state[k], loaded_state[k]) for k in state)


@pytest.mark.parametrize("granularity", ["word", "sentence", "token"])
def test_processor_output_runs_through_the_model_at_each_granularity(granularity):
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_config(language_granularity=granularity)).eval()
    processor = LiamProcessor.from_config(model.config)
    assert processor.language_granularity == granularity
    with torch.no_grad():
        out = model(**processor(**tiny_episodes()))
    assert out.action_logits.shape == (2, 3, 14) and out.object_logits.shape == (2, 3, 82)
    assert out.loss is not None and torch.isfinite(out.loss)


def test_plain_save_pretrained_also_writes_remote_code(tmp_path, tiny_processor):
    """Registration on import makes the transformers save_pretrained itself write auto_map and the code."""
    from transformers import AutoProcessor

    model = LiamForActionPrediction(tiny_config())  # fresh: its config has no auto_map yet
    assert getattr(model.config, "auto_map", None) is None
    model.save_pretrained(tmp_path / "m")
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["auto_map"]["AutoConfig"] == "configuration_liam.LiamConfig"
    assert config["auto_map"]["AutoModel"] == "modeling_liam.LiamForActionPrediction"
    assert {"configuration_liam.py", "modeling_liam.py", "model.safetensors"} <= set(
        os.listdir(tmp_path / "m")
    )
    tiny_processor.save_pretrained(tmp_path / "p")  # a processor-only folder
    assert (tmp_path / "p" / "processing_liam.py").exists()
    assert type(AutoProcessor.from_pretrained(tmp_path / "p")) is LiamProcessor


# --- model card ---------------------------------------------------------------------------------


RESULTS = {"valid_seen": {"accuracy": 78.08, "macro_f1": 71.69}, "valid_unseen": {"accuracy": 76.49}}


def test_model_card_metadata_and_results():
    from huggingface_hub import ModelCard

    text = hub.make_model_card(
        tiny_config(), RESULTS, repo_id="someone/liam-tiny", datasets=["someone/alfred"]
    )
    card = ModelCard(text)
    data = card.data
    assert data.library_name == "transformers"
    assert {"liam", "alfred", "custom_code"} <= set(data.tags)
    assert data.datasets == ["someone/alfred"]
    assert set(data.metrics) == {"accuracy", "f1"}
    got = {(r.dataset_split, r.metric_type): r.metric_value for r in data.eval_results}
    assert got == {
        ("valid_seen", "accuracy"): 78.08,
        ("valid_seen", "f1"): 71.69,
        ("valid_unseen", "accuracy"): 76.49,
    }
    assert "macro-F1" in card.text and "13 real classes" in card.text
    assert 'AutoModel.from_pretrained("someone/liam-tiny", trust_remote_code=True)' in card.text


def test_model_card_without_results_has_no_model_index():
    from huggingface_hub import ModelCard

    card = ModelCard(hub.make_model_card(tiny_config()))
    assert card.data.eval_results is None and "model-index" not in card.content
    assert card.data.library_name == "transformers"


def test_model_card_rejects_malformed_results():
    with pytest.raises(TypeError, match=r"results\['valid_seen'\] must map metric names to numbers"):
        hub.make_model_card(tiny_config(), {"valid_seen": 0.7})
    with pytest.raises(TypeError, match=r"results\['valid_seen'\]\['accuracy'\] must be a number"):
        hub.make_model_card(tiny_config(), {"valid_seen": {"accuracy": "high"}})


# --- push -----------------------------------------------------------------------------------------


@pytest.fixture
def fake_hub(monkeypatch):
    """Intercept HfApi: record create_repo / create_commit calls, fail on any other upload path."""
    from huggingface_hub import HfApi
    from huggingface_hub.hf_api import CommitInfo, RepoUrl

    calls = {"create_repo": [], "create_commit": []}

    def create_repo(self, repo_id, **kwargs):
        calls["create_repo"].append((repo_id, kwargs))
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def create_commit(self, repo_id, operations, **kwargs):
        payload = {}
        for op in operations:
            source = op.path_or_fileobj
            payload[op.path_in_repo] = (
                Path(source).read_bytes() if isinstance(source, (str, Path)) else source
            )
        calls["create_commit"].append({"repo_id": repo_id, "payload": payload, **kwargs})
        return CommitInfo(
            commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}",
            commit_message=kwargs.get("commit_message", ""),
            commit_description="",
            oid="0" * 40,
        )

    def forbidden(self, *args, **kwargs):
        raise AssertionError("push_to_hub must upload in one create_commit call")

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "create_commit", create_commit)
    monkeypatch.setattr(HfApi, "upload_folder", forbidden)
    monkeypatch.setattr(HfApi, "upload_file", forbidden)
    return calls


def test_push_uploads_model_processor_and_card_in_one_commit(fake_hub, tiny_model, tiny_processor, saved):
    info = hub.push_to_hub(
        tiny_model, tiny_processor, "someone/liam-tiny", RESULTS, private=True, token="hf_x"
    )
    assert info.oid == "0" * 40
    assert fake_hub["create_repo"] == [
        ("someone/liam-tiny", {"repo_type": "model", "private": True, "exist_ok": True})
    ]
    (commit,) = fake_hub["create_commit"]
    payload = commit["payload"]
    assert commit["repo_id"] == "someone/liam-tiny"
    assert set(payload) == set(os.listdir(saved))  # the same files as a saved folder
    for name in ("model.safetensors", "tokenizer.json", "processor_config.json"):
        assert payload[name] == (saved / name).read_bytes(), name
    assert payload["modeling_liam.py"] == (REPO / "modeling" / "modeling_liam.py").read_bytes()
    assert payload["processing_liam.py"] == (REPO / "processing" / "processing_liam.py").read_bytes()
    assert json.loads(payload["config.json"])["auto_map"] == hub.MODEL_AUTO_MAP
    card = payload["README.md"].decode()
    assert card.startswith("---\n") and "library_name: transformers" in card and "value: 78.08" in card


def test_push_dry_run_writes_the_folder_only(fake_hub, tmp_path, tiny_model, tiny_processor):
    folder = hub.push_to_hub(
        tiny_model, tiny_processor, "someone/liam-tiny", RESULTS, dry_run_dir=tmp_path / "dry"
    )
    assert fake_hub == {"create_repo": [], "create_commit": []}
    assert {"model.safetensors", "config.json", "README.md", "processing_liam.py"} <= set(os.listdir(folder))
    assert "value: 78.08" in (Path(folder) / "README.md").read_text()


def test_push_rejects_a_bad_repo_id(fake_hub, tiny_model, tiny_processor):
    with pytest.raises(ValueError, match="repo_id must be 'name' or 'namespace/name'"):
        hub.push_to_hub(tiny_model, tiny_processor, "a/b/c")
