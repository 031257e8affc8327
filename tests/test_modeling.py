"""LiamConfig and LiamForActionPrediction (docs/design.md 1.1-1.5, 3).

Causality of the attention, the key/value cache, save/load, the precomputed-feature path, losses, backbones,
open_clip checkpoints and input errors.
"""

from __future__ import annotations

import argparse
import copy
import time

import pytest
import torch
from conftest import TINY_CLIP_CONFIG, tiny_liam_config
from liam_hf.modeling.configuration_liam import LiamConfig
from liam_hf.modeling.modeling_liam import (
    TOKEN_ACTION,
    TOKEN_FRAME,
    TOKEN_LANGUAGE,
    TOKEN_MAP,
    LiamForActionPrediction,
    LiamForContrastivePretraining,
    build_open_clip_model,
    liam_attention_mask,
    reads_class_token_only,
    self_attention_block,
)
from liam_hf.processing.processing_liam import LiamProcessor

ATOL = 1e-5


def tiny_config(**overrides) -> LiamConfig:
    # large random weights, so that every dependence shows in the outputs
    return tiny_liam_config(**{"max_position_embeddings": 256, "initializer_range": 0.2, **overrides})


def make_model(**overrides) -> LiamForActionPrediction:
    torch.manual_seed(0)
    return LiamForActionPrediction(tiny_config(**overrides)).eval()


def text_rows(batch: int, rows: list[int], seed: int = 0) -> torch.Tensor:
    """CLIP-like token rows (start, 1-3 word tokens, end, zero padding); rows[b] real rows per episode."""
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros(batch, max(rows), 77, dtype=torch.long)
    for b in range(batch):
        for r in range(rows[b]):
            n = int(torch.randint(1, 4, (1,), generator=g))
            ids[b, r, 0] = 49406
            ids[b, r, 1 : 1 + n] = torch.randint(300, 40000, (n,), generator=g)
            ids[b, r, 1 + n] = 49407
    return ids


def episode(batch: int = 2, steps: int = 6, seed: int = 0, size: int = 32, channels: int = 4) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "input_ids": text_rows(batch, [3] * batch, seed),
        "pixel_values": torch.randn(batch, steps, 3, size, size, generator=g),
        "action_ids": torch.randint(0, 13, (batch, steps), generator=g),
        "maps": torch.rand(batch, steps, channels, 60, 60, generator=g),
    }


def outputs(model: LiamForActionPrediction, **inputs) -> tuple[torch.Tensor, ...]:
    with torch.no_grad():
        out = model(**inputs)
    return out.action_logits, out.object_logits, out.progress


@pytest.fixture(scope="module")
def model() -> LiamForActionPrediction:
    return make_model()


# --- configuration ---------------------------------------------------------------------------------


def test_config_defaults_are_the_papers_and_rebuild_offline(tmp_path):
    config = LiamConfig()
    assert (config.hidden_size, config.num_hidden_layers, config.num_attention_heads) == (768, 2, 8)
    assert (config.intermediate_size, config.num_input_actions, config.max_position_embeddings) == (
        768,
        1,
        1250,
    )
    assert config.object_loss_weight == config.progress_loss_weight == 0.1 and config.triple_alpha == 0.8
    assert config.clip_model_config["vision_cfg"]["patch_size"] == 32  # ViT-B-32 looked up and stored
    assert (config.image_size, config.context_length) == (224, 77)
    assert config.num_actions == 14 and config.num_objects == 82 and config.id2label[12] == "<<stop>>"
    config.save_pretrained(tmp_path)
    assert LiamConfig.from_pretrained(tmp_path).clip_model_config == config.clip_model_config


def test_processor_image_settings_follow_the_config_preprocess_cfg():
    """The processor owns preprocessing; it reads the backbone's and the pretrained tag's settings."""
    clip = copy.deepcopy(TINY_CLIP_CONFIG)
    clip["preprocess_cfg"] = {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
    processor = LiamProcessor.from_config(tiny_config(clip_model_config=clip))
    assert (
        processor.image_mean == [0.0] * 3 and processor.image_std == [1.0] * 3 and processor.image_size == 32
    )
    processor = LiamProcessor.from_config(tiny_config(clip_preprocess_cfg={"mean": [0.5] * 3}))
    assert processor.image_mean == [0.5] * 3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"language_granularity": "char"}, "language_granularity"),
        ({"object_loss_steps": "some"}, "object_loss_steps"),
        ({"pretraining_stage": "both"}, "pretraining_stage"),
        ({"hidden_size": 30, "num_attention_heads": 4}, "multiple of num_attention_heads"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**kwargs)


def test_unknown_open_clip_name_is_a_clear_error():
    with pytest.raises(ValueError, match="not an open_clip model config"):
        LiamConfig(clip_model_name="ViT-Nope-99")


# --- the attention mask ------------------------------------------------------------------------------


def test_attention_mask_follows_design_1_4():
    # one episode: 2 language tokens, steps 0..2 of frames / maps, action tokens a_0, a_1 (steps 0, 1)
    types = [TOKEN_LANGUAGE] * 2 + [TOKEN_FRAME] * 3 + [TOKEN_ACTION] * 2 + [TOKEN_MAP] * 3
    steps = [-1, -1, 0, 1, 2, 0, 1, 0, 1, 2]
    t, s = torch.tensor([types]), torch.tensor([steps])
    v = torch.ones_like(t, dtype=torch.bool)
    for k, actions_seen_by_frame2 in ((1, {1}), (0, {0, 1})):
        mask = liam_attention_mask(t, s, v, t, s, v, num_input_actions=k)[0]
        assert mask[0].tolist() == [True, True] + [False] * 8  # language -> language only
        frame2 = mask[4]
        assert frame2[:2].all() and frame2[2:5].all() and frame2[7:10].all()  # language, frames / maps 0..2
        assert {steps[j] for j in (5, 6) if frame2[j]} == actions_seen_by_frame2
        frame0 = mask[2]
        assert not frame0[5:7].any() and not frame0[3:5].any() and not frame0[8:].any()  # no a_0, no future
        # the map and the action token of step 1 attend as frame 1 does
        assert torch.equal(mask[8], mask[3]) and torch.equal(mask[6], mask[3])


# --- causality (docs/design.md 1.4 invariant) ---------------------------------------------------------------


@pytest.mark.parametrize("num_input_actions", [1, 0, 2])
def test_step_t_ignores_later_steps_and_its_own_action(num_input_actions):
    model = make_model(num_input_actions=num_input_actions)
    base = episode(batch=1, steps=6, seed=1)
    ref = outputs(model, **base)
    for t in range(6):
        changed = copy.deepcopy(base)
        changed["pixel_values"][:, t + 1 :] = torch.randn_like(changed["pixel_values"][:, t + 1 :])
        changed["maps"][:, t + 1 :] = torch.rand_like(changed["maps"][:, t + 1 :])
        changed["action_ids"][:, t:] = (changed["action_ids"][:, t:] + 1) % 12  # a_t and later
        new = outputs(model, **changed)
        for a, b in zip(ref, new, strict=True):
            torch.testing.assert_close(a[:, : t + 1], b[:, : t + 1], rtol=0, atol=ATOL)
    # and step t does depend on a_{t-1}, frame t and map t
    for key, t in (("action_ids", 2), ("pixel_values", 3), ("maps", 3)):
        changed = copy.deepcopy(base)
        if key == "action_ids":
            changed[key][:, t - 1] = (changed[key][:, t - 1] + 1) % 12
        else:
            changed[key][:, t] = changed[key][:, t] + 1.0
        new = outputs(model, **changed)
        assert (new[0][:, t] - ref[0][:, t]).abs().max() > 100 * ATOL, key


def test_padding_in_the_batch_changes_nothing(model):
    long_ep = episode(batch=1, steps=6, seed=2)
    short_ep = episode(batch=1, steps=4, seed=3)
    short_ep["input_ids"] = text_rows(1, [2], seed=4)
    batch = {
        "input_ids": torch.zeros(2, 3, 77, dtype=torch.long),
        "pixel_values": torch.zeros(2, 6, 3, 32, 32),
        "action_ids": torch.full((2, 6), 13),
        "maps": torch.zeros(2, 6, 4, 60, 60),
        "step_mask": torch.tensor([[1] * 6, [1] * 4 + [0] * 2]),
    }
    batch["input_ids"][0] = long_ep["input_ids"][0]
    batch["input_ids"][1, :2] = short_ep["input_ids"][0]
    for key in ("pixel_values", "action_ids", "maps"):
        batch[key][0] = long_ep[key][0]
        batch[key][1, :4] = short_ep[key][0]
    joint = outputs(model, **batch)
    alone_long, alone_short = outputs(model, **long_ep), outputs(model, **short_ep)
    for j, a, b in zip(joint, alone_long, alone_short, strict=True):
        torch.testing.assert_close(j[0], a[0], rtol=0, atol=ATOL)
        torch.testing.assert_close(j[1, :4], b[0], rtol=0, atol=ATOL)


# --- key/value cache ----------------------------------------------------------------------------------------


def test_cached_steps_equal_the_full_forward(model):
    ep = episode(batch=2, steps=7, seed=5)
    full = outputs(model, **ep)
    with torch.no_grad():
        # language only, then one step at a time with the true previous actions
        cache = model(input_ids=ep["input_ids"], use_cache=True).past_key_values
        for t in range(7):
            prev = ep["action_ids"][:, t - 1 : t] if t else torch.full((2, 1), 13)
            out = model(
                pixel_values=ep["pixel_values"][:, t : t + 1],
                maps=ep["maps"][:, t : t + 1],
                previous_action_ids=prev,
                past_key_values=cache,
            )
            cache = out.past_key_values
            for a, b in zip(full, (out.action_logits, out.object_logits, out.progress), strict=True):
                torch.testing.assert_close(b[:, 0], a[:, t], rtol=0, atol=1e-4)
        assert cache.num_steps == 7
        # a prefix of 3 steps through action_ids (a_2 kept pending), then 4 steps in one call
        out = model(**{k: v[:, :3] if k != "input_ids" else v for k, v in ep.items()}, use_cache=True)
        rest = {k: v[:, 3:] for k, v in ep.items() if k != "input_ids"}
        out2 = model(**rest, past_key_values=out.past_key_values)
    torch.testing.assert_close(out2.action_logits, full[0][:, 3:], rtol=0, atol=1e-4)
    torch.testing.assert_close(out.action_logits, full[0][:, :3], rtol=0, atol=1e-4)


def test_cache_misuse_is_a_clear_error(model):
    ep = episode(batch=1, steps=3)
    with torch.no_grad():
        cache = model(input_ids=ep["input_ids"], use_cache=True).past_key_values
        with pytest.raises(ValueError, match="already holds the language"):
            model(input_ids=ep["input_ids"], pixel_values=ep["pixel_values"][:, :1], past_key_values=cache)
        model(pixel_values=ep["pixel_values"][:, :1], maps=ep["maps"][:, :1], past_key_values=cache)
        with pytest.raises(ValueError, match="previous_action_ids"):
            model(pixel_values=ep["pixel_values"][:, 1:2], maps=ep["maps"][:, 1:2], past_key_values=cache)
        with pytest.raises(ValueError, match="every step real"):
            model(**ep, step_mask=torch.tensor([[1, 1, 0]]), use_cache=True)


# --- save / load, features ----------------------------------------------------------------------------------


def test_save_load_gives_identical_outputs_text_path_included(model, tmp_path):
    ep = episode(batch=2, steps=4, seed=6)
    model.save_pretrained(tmp_path)
    loaded = LiamForActionPrediction.from_pretrained(tmp_path).eval()
    for a, b in zip(outputs(model, **ep), outputs(loaded, **ep), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    ids = ep["input_ids"][0]
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.get_text_features(ids), model.get_text_features(ids), rtol=0, atol=0
        )
    causal = torch.full((77, 77), float("-inf")).triu(1)
    assert torch.equal(loaded.clip.attn_mask, causal)
    assert loaded.action_decoder.weight is loaded.action_embeddings.weight
    assert loaded.clip_fingerprint() == model.clip_fingerprint()


def test_action_head_is_tied_to_the_action_embedding(model):
    assert model.action_decoder.weight is model.action_embeddings.weight
    assert model._tied_weights_keys == {"action_decoder.weight": "action_embeddings.weight"}
    ep = episode(batch=1, steps=3)
    with torch.no_grad():
        out = model(**ep)
        by_hand = model.action_head(out.frame_hidden_states) @ model.action_embeddings.weight.t()
    torch.testing.assert_close(out.action_logits, by_hand)


@pytest.mark.parametrize("granularity", ["word", "sentence", "token"])
def test_ids_and_pixels_equal_precomputed_features(granularity):
    model = make_model(language_granularity=granularity)
    ep = episode(batch=2, steps=4, seed=7)
    ep["input_ids"][1, 2] = 0  # a padding row
    with torch.no_grad():
        text_embeds, text_mask = model.encode_language(ep["input_ids"])
        image_embeds = model.encode_frames(ep["pixel_values"])
    rows = (ep["input_ids"] != 0).any(-1)
    if granularity == "token":
        assert text_mask.sum().item() == (ep["input_ids"] != 0).sum().item()
    else:
        assert text_mask.sum(1).tolist() == rows.sum(1).tolist()
    precomputed = {
        "text_embeds": text_embeds,
        "text_attention_mask": text_mask,
        "image_embeds": image_embeds,
        "action_ids": ep["action_ids"],
        "maps": ep["maps"],
    }
    for a, b in zip(outputs(model, **ep), outputs(model, **precomputed), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_token_features_agree_with_pooled_text_features(model):
    ids = text_rows(1, [3], seed=8)[0]
    with torch.no_grad():
        tokens, valid = model.get_text_token_features(ids)
        pooled = model.get_text_features(ids)
    eot = ids.argmax(dim=1)
    torch.testing.assert_close(tokens[torch.arange(3), eot], pooled, rtol=0, atol=1e-5)
    assert valid.sum(1).tolist() == (eot + 1).tolist()


def test_clip_is_frozen_and_stays_in_eval_mode(model):
    ep = episode(batch=1, steps=3)
    model.train()
    try:
        assert not model.clip.training and model.layers[0].training
        assert not any(p.requires_grad for p in model.clip.parameters())
        model(**ep, labels=ep["action_ids"], object_labels=torch.zeros_like(ep["action_ids"])).loss.backward()
        assert model.frame_adapter.shortcut.weight.grad is not None
        # every trainable parameter gets a gradient (what DDP needs)
        trainable = {n for n, p in model.named_parameters() if p.requires_grad}
        assert trainable == {n for n, p in model.named_parameters() if p.grad is not None}
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_fingerprint_changes_with_the_clip_weights():
    a, b = make_model(), make_model()
    assert a.clip_fingerprint() == b.clip_fingerprint()
    with torch.no_grad():
        b.clip.ln_final.weight[0] += 1
    assert a.clip_fingerprint() != b.clip_fingerprint()


def test_fingerprint_reads_the_processors_preprocessing():
    """The processor owns preprocessing: the fingerprint hashes the settings it applies."""
    model = make_model()
    processor = LiamProcessor.from_config(model.config)
    other = LiamProcessor.from_config(model.config)
    assert model.clip_fingerprint(processor) == model.clip_fingerprint(other)
    other.image_mean = [0.5, 0.5, 0.5]
    assert model.clip_fingerprint(processor) != model.clip_fingerprint(other)
    assert not hasattr(model.config, "image_mean")


# --- inputs without pixels / maps ---------------------------------------------------------------------------


def test_use_images_false_uses_one_learned_frame_vector():
    model = make_model(use_images=False, use_map=False)
    ep = episode(batch=1, steps=4)
    out = model(input_ids=ep["input_ids"], action_ids=ep["action_ids"])
    assert out.action_logits.shape == (1, 4, 14)
    assert model.map_encoder is None
    with pytest.raises(ValueError, match="use_images=False"):
        model(input_ids=ep["input_ids"], action_ids=ep["action_ids"], pixel_values=ep["pixel_values"])
    with pytest.raises(ValueError, match="use_map=False"):
        model(input_ids=ep["input_ids"], action_ids=ep["action_ids"], maps=ep["maps"])


# --- losses -------------------------------------------------------------------------------------------------


def test_loss_terms_follow_design_1_5(model):
    ep = episode(batch=1, steps=4, seed=9)
    labels = torch.tensor([[4, 5, 2, 12]])  # MoveAhead, PickupObject (interaction), RotateLeft, stop
    objects = torch.tensor([[0, 2, 0, 0]])
    with torch.no_grad():
        out = model(**ep, labels=labels, object_labels=objects)
        out_all = LiamForActionPrediction.forward(
            model, **ep, labels=torch.tensor([[4, 5, 2, -100]]), object_labels=objects
        )
    ce = torch.nn.functional.cross_entropy
    torch.testing.assert_close(out.loss_action, ce(out.action_logits[0], labels[0]))
    torch.testing.assert_close(out.loss_object, ce(out.object_logits[0, 1:2], objects[0, 1:2]))
    target = torch.tensor([0.25, 0.5, 0.75, 1.0])
    torch.testing.assert_close(out.loss_progress, ((out.progress[0] - target) ** 2).mean())
    torch.testing.assert_close(out.loss, out.loss_action + 0.1 * out.loss_object + 0.1 * out.loss_progress)
    # -100 is ignored
    torch.testing.assert_close(out_all.loss_action, ce(out.action_logits[0, :3], labels[0, :3]))
    every = make_model(object_loss_steps="all")
    with torch.no_grad():
        out = every(**ep, labels=labels, object_labels=objects)
    torch.testing.assert_close(out.loss_object, ce(out.object_logits[0], objects[0]))


# --- input errors -------------------------------------------------------------------------------------------


def test_mismatched_steps_and_shapes_are_clear_errors(model):
    ep = episode(batch=1, steps=4)
    bad = dict(ep, action_ids=ep["action_ids"][:, :3])
    with pytest.raises(ValueError, match=r"pixel_values \(B, T\) = \(1, 4\).*action_ids \(B, T\) = \(1, 3\)"):
        model(**bad)
    with pytest.raises(ValueError, match=r"maps \(B, T\) = \(1, 2\)"):
        model(**dict(ep, maps=ep["maps"][:, :2]))
    with pytest.raises(
        ValueError, match=r"maps must have shape \(B, T, 4, 60, 60\).*got \(1, 4, 3, 60, 60\)"
    ):
        model(**dict(ep, maps=ep["maps"][:, :, :3]))
    with pytest.raises(ValueError, match=r"maps must have shape .*got \(1, 4, 4, 120, 120\)"):
        model(**dict(ep, maps=torch.zeros(1, 4, 4, 120, 120)))
    with pytest.raises(ValueError, match=r"pixel_values must have shape \(B, T, 3, 32, 32\)"):
        model(**dict(ep, pixel_values=torch.zeros(1, 4, 3, 64, 64)))
    with pytest.raises(ValueError, match="maps .* are required"):
        model(**{k: v for k, v in ep.items() if k != "maps"})
    with pytest.raises(ValueError, match="either pixel_values or image_embeds"):
        model(**ep, image_embeds=torch.zeros(1, 4, 32))
    with pytest.raises(ValueError, match=r"text_attention_mask must have shape \(B, m\)"):
        model(text_embeds=torch.zeros(1, 3, 32), **{k: v for k, v in ep.items() if k != "input_ids"})
    with pytest.raises(ValueError, match=r"input_ids must have shape \(B, L, 77\)"):
        model(**dict(ep, input_ids=ep["input_ids"][0]))
    with pytest.raises(ValueError, match="language inputs have batch size 2"):
        model(**dict(ep, input_ids=text_rows(2, [1, 1])))
    with pytest.raises(TypeError, match="unexpected model inputs"):
        model(**ep, pixel_value=ep["pixel_values"])


def test_processor_batches_run_through_the_model(model):
    processing = pytest.importorskip("liam_hf.processing.processing_liam")
    if not hasattr(processing, "LiamProcessor"):
        pytest.skip("processor not built yet")
    import numpy as np

    processor = processing.LiamProcessor.from_config(model.config)
    rng = np.random.default_rng(0)
    batch = processor(
        instructions=[["Go to the sink.", "Turn left."], "Pick up the apple."],
        frames=[[rng.integers(0, 256, (40, 50, 3), dtype=np.uint8) for _ in range(n)] for n in (3, 2)],
        actions=[["MoveAhead", "PickupObject", "<<stop>>"], ["RotateLeft", "<<stop>>"]],
        objects=[[None, "Apple", None], [None, None]],
        maps=[rng.random((n, 4, 120, 120), dtype=np.float32) for n in (3, 2)],
        return_tensors="pt",
    )
    with torch.no_grad():
        out = model(**batch)
    assert out.action_logits.shape == (2, 3, 14) and torch.isfinite(out.loss)


# --- open_clip backbones and checkpoints --------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["ViT-B-32", "RN50", "MobileCLIP2-S0", pytest.param("MobileCLIP-S1", marks=pytest.mark.slow)]
)
def test_models_build_from_open_clip_configs(name):
    start = time.time()
    model = LiamForActionPrediction.from_open_clip(name, hidden_size=64, num_attention_heads=4).eval()
    size = model.config.image_size
    ids = text_rows(1, [2])
    with torch.no_grad():
        out = model(
            input_ids=ids,
            pixel_values=torch.randn(1, 2, 3, size, size),
            action_ids=torch.tensor([[4, 12]]),
            maps=torch.rand(1, 2, 4, 60, 60),
        )
    assert out.action_logits.shape == (1, 2, 14) and torch.isfinite(out.action_logits).all()
    assert model.config.clip_model_name == name and model.config.clip_pretrained is None
    assert time.time() - start < 60


def _tiny_clip_weights(width: int = 32) -> dict[str, torch.Tensor]:
    cfg = copy.deepcopy(TINY_CLIP_CONFIG)
    cfg["text_cfg"]["width"] = width
    torch.manual_seed(1)
    return build_open_clip_model(cfg).state_dict()


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_a_local_open_clip_checkpoint_loads(tmp_path, suffix):
    weights = _tiny_clip_weights()
    path = tmp_path / f"open_clip_model{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(weights, str(path))
    else:
        torch.save({"state_dict": {f"module.{k}": v for k, v in weights.items()}}, path)
    model = LiamForActionPrediction.from_open_clip(
        "tiny",
        pretrained=str(path),
        clip_model_config=copy.deepcopy(TINY_CLIP_CONFIG),
        hidden_size=32,
        num_attention_heads=4,
    )
    loaded = model.clip.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in weights.items())
    assert model.config.clip_pretrained == str(path)


def test_weights_of_another_architecture_are_a_clear_error(tmp_path):
    path = tmp_path / "other.pt"
    torch.save(_tiny_clip_weights(width=64), path)
    with pytest.raises(
        ValueError,
        match=(
            r"other\.pt do not fit .*shape mismatches.*positional_embedding: checkpoint \(77, 64\) vs "
            r"model \(77, 32\)"
        ),
    ):
        LiamForActionPrediction.from_open_clip(
            "tiny",
            pretrained=str(path),
            clip_model_config=copy.deepcopy(TINY_CLIP_CONFIG),
            hidden_size=32,
            num_attention_heads=4,
        )
    pickled = tmp_path / "pickle.pt"
    torch.save({"model": argparse.Namespace(weights=1)}, pickled)  # a free pickle: refused
    with pytest.raises(ValueError, match="could not read open_clip weights from .*pickle.pt"):
        LiamForActionPrediction.from_open_clip("ViT-B-32", pretrained=str(pickled))


def test_unknown_pretrained_tag_lists_the_tags_without_downloading():
    with pytest.raises(ValueError, match="neither an existing file nor an open_clip pretrained tag.*laion2b"):
        LiamForActionPrediction.from_open_clip("ViT-B-32", pretrained="no-such-tag")


def test_only_a_pretrained_tag_downloads_and_its_preprocessing_is_kept(tmp_path, monkeypatch):
    import open_clip

    path = tmp_path / "tag_weights.safetensors"
    from safetensors.torch import save_file

    save_file(_tiny_clip_weights(), str(path))
    calls = []
    tag_cfg = {"hf_hub": "org/repo/", "mean": (0.0, 0.0, 0.0), "std": (1.0, 1.0, 1.0), "quick_gelu": False}
    monkeypatch.setattr(
        open_clip, "get_pretrained_cfg", lambda name, tag: tag_cfg if tag == "some_tag" else {}
    )
    monkeypatch.setattr(open_clip, "download_pretrained", lambda cfg, **kw: calls.append(cfg) or str(path))
    kwargs = {
        "clip_model_config": copy.deepcopy(TINY_CLIP_CONFIG),
        "hidden_size": 32,
        "num_attention_heads": 4,
    }
    LiamForActionPrediction.from_open_clip("tiny", **copy.deepcopy(kwargs))
    assert calls == []  # no tag: nothing downloads
    model = LiamForActionPrediction.from_open_clip("tiny", pretrained="some_tag", **kwargs)
    assert len(calls) == 1
    processor = LiamProcessor.from_config(model.config)
    assert processor.image_mean == [0.0] * 3 and processor.image_std == [1.0] * 3
    assert model.config.clip_pretrained == "some_tag"
    weights = _tiny_clip_weights()
    assert all(torch.equal(model.clip.state_dict()[k], v) for k, v in weights.items())


def test_bf16_autocast_runs_forward_and_backward():
    model = make_model().train()
    ep = episode(batch=2, steps=3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(**ep, labels=ep["action_ids"])
    out.loss.backward()
    assert torch.isfinite(out.loss) and model.action_head.weight.grad is not None


@pytest.mark.parametrize("name", ["RN50", pytest.param("MobileCLIP2-S0", marks=pytest.mark.slow)])
def test_open_clip_backbones_survive_save_and_load(name, tmp_path):
    torch.manual_seed(0)
    model = LiamForActionPrediction.from_open_clip(name, hidden_size=64, num_attention_heads=4).eval()
    size = model.config.image_size
    inputs = {
        "input_ids": text_rows(1, [2]),
        "pixel_values": torch.randn(1, 2, 3, size, size),
        "action_ids": torch.tensor([[4, 12]]),
        "maps": torch.rand(1, 2, 4, 60, 60),
    }
    model.save_pretrained(tmp_path)
    loaded = LiamForActionPrediction.from_pretrained(tmp_path).eval()
    for a, b in zip(outputs(model, **inputs), outputs(loaded, **inputs), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_liam_linear_equals_nn_linear_on_few_rows_and_is_nn_linear_when_training():
    from liam_hf.modeling.modeling_liam import FEW_ROWS, LiamLinear

    torch.manual_seed(0)
    fast, plain = LiamLinear(48, 40), torch.nn.Linear(48, 40)
    plain.load_state_dict(fast.state_dict())
    no_bias = LiamLinear(48, 40, bias=False)
    for shape in [(1, 48), (FEW_ROWS, 48), (1, 3, 48), (2, 2, 48), (FEW_ROWS + 1, 48), (0, 48)]:
        x = torch.randn(*shape)
        with torch.no_grad():
            torch.testing.assert_close(fast(x), plain(x), rtol=0, atol=1e-6)
            assert fast(x).shape == (*shape[:-1], 40) and fast(x).is_contiguous()
            torch.testing.assert_close(no_bias(x), x @ no_bias.weight.t(), rtol=0, atol=1e-6)
    x = torch.randn(1, 3, 48, requires_grad=True)
    assert torch.equal(fast(x), plain(x))  # a gradient to compute: nn.Linear's own kernel
    assert list(fast.state_dict()) == ["weight", "bias"]


def test_self_attention_blocks_project_queries_keys_and_values_in_one_product():
    from open_clip.transformer import ResidualAttentionBlock
    from torch.overrides import TorchFunctionMode

    torch.manual_seed(0)
    block = ResidualAttentionBlock(64, 4).eval()
    x = torch.randn(2, 17, 64)
    weights = []

    class Linears(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func is torch.nn.functional.linear:
                weights.append(args[1].shape[0])
            return func(*args, **(kwargs or {}))

    with torch.no_grad(), Linears():
        out = self_attention_block(block, x)
    assert weights == [3 * 64, 64, 4 * 64, 64]  # q/k/v, output, MLP in and out
    with torch.no_grad():
        torch.testing.assert_close(out, block(x))
    weights.clear()
    with Linears():  # with a gradient to compute: open_clip's own block, bit for bit
        trained = self_attention_block(block, x)
    assert weights == [64, 64, 64, 64, 4 * 64, 64] and torch.equal(trained, block(x))


@pytest.mark.parametrize(
    "vision_cfg, fast",
    [
        ({"image_size": 32, "layers": 2, "width": 64, "patch_size": 8}, True),  # 17 tokens, 2 blocks
        ({"image_size": 32, "layers": 1, "width": 64, "patch_size": 16}, True),  # the last block is the first
        ({"image_size": 32, "layers": 2, "width": 64, "patch_size": 8, "pool_type": "avg"}, False),
        ({"image_size": 64, "layers": [1, 1, 1, 1], "width": 16}, False),  # a ModifiedResNet
    ],
)
def test_image_features_take_the_class_token_row_of_the_last_block_where_pooling_reads_only_it(
    vision_cfg, fast
):
    clip_config = {**copy.deepcopy(TINY_CLIP_CONFIG), "vision_cfg": vision_cfg}
    torch.manual_seed(0)
    model = LiamForContrastivePretraining(tiny_liam_config(clip_model_config=clip_config))
    assert reads_class_token_only(model.clip.visual) is fast
    size = vision_cfg["image_size"]
    pixels = torch.randn(3, 3, size, size)
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model.get_image_features(pixels), model.clip.encode_image(pixels))
    model.train()  # the pre-training stages train the tower through the same call: equal gradients
    params = list(model.clip.visual.parameters())
    grads = torch.autograd.grad(model.get_image_features(pixels).square().sum(), params, allow_unused=True)
    expected = torch.autograd.grad(model.clip.encode_image(pixels).square().sum(), params, allow_unused=True)
    for got, want in zip(grads, expected, strict=True):
        if want is None:
            assert got is None
        else:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
