"""LiamForContrastivePretraining (docs/design.md 1.6, 1.7).

The image-action loss against a hand computation, the temperature clamp, the stage-2 weights and accuracies,
and initialising action prediction from it.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from conftest import TINY_CLIP_CONFIG, tiny_liam_config
from liam_hf.modeling.configuration_liam import LiamConfig
from liam_hf.modeling.modeling_liam import (
    LiamForActionPrediction,
    LiamForContrastivePretraining,
    image_action_loss,
)


def make_model(**overrides) -> LiamForContrastivePretraining:
    torch.manual_seed(0)
    return LiamForContrastivePretraining(tiny_liam_config(**overrides)).eval()


def text_rows(batch: int, rows: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    ids = torch.zeros(batch, rows, 77, dtype=torch.long)
    ids[:, :, 0] = 49406
    ids[:, :, 1:3] = torch.randint(300, 40000, (batch, rows, 2), generator=g)
    ids[:, :, 3] = 49407
    return ids


def test_image_action_loss_equals_a_hand_computation_with_repeated_actions():
    # 4 pairs, actions [a, b, a, a] -> 2 columns; S given
    s = [[2.0, 0.5], [0.1, 1.0], [0.3, 0.2], [1.5, -1.0]]
    targets = [0, 1, 0, 0]
    # I2A: rows are one-hot, KL = -log softmax_row(S)[i, target_i], averaged over the 4 pairs
    i2a = 0.0
    for i, row in enumerate(s):
        i2a += -(row[targets[i]] - math.log(sum(math.exp(v) for v in row)))
    i2a /= 4
    # A2I: column j's target spreads 1/count_j over its pairs;
    # KL = sum q (log q - log softmax_col), per column
    a2i = 0.0
    for j in range(2):
        column = [row[j] for row in s]
        log_norm = math.log(sum(math.exp(v) for v in column))
        members = [i for i, t in enumerate(targets) if t == j]
        for i in members:
            q = 1.0 / len(members)
            a2i += q * (math.log(q) - (column[i] - log_norm))
    a2i /= 2
    expected = (i2a + a2i) / 2
    got = image_action_loss(torch.tensor(s, dtype=torch.float64), torch.tensor(targets))
    assert abs(got.item() - expected) < 1e-12


def test_stage1_forward_builds_pairs_of_consecutive_frames_and_unique_actions():
    model = make_model()
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, 5, 32, generator=g)
    # episode 0: a_0..a_4 = 2, 4, 2, stop, pad -> pairs (0,1):2 (1,2):4 (2,3):2 ; (3,4) has stop
    # episode 1: 4 real steps: 4, 4, 5, stop -> pairs 4, 4, 5
    actions = torch.tensor([[2, 4, 2, 12, 13], [4, 4, 5, 12, 13]])
    step_mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 1, 0]])
    with torch.no_grad():
        out = model(image_embeds=feats, action_ids=actions, step_mask=step_mask)
        assert out.pair_action_ids.tolist() == [2, 4, 2, 4, 4, 5]
        assert out.unique_action_ids.tolist() == [2, 4, 5]
        # the same by hand: fusion of (frame t, frame t+1), cosine with the 3 action embeddings / 0.07
        index = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
        first = torch.stack([feats[b, t] for b, t in index])
        second = torch.stack([feats[b, t + 1] for b, t in index])
        fused = F.normalize(model.fusion(first, second), dim=-1)
        columns = F.normalize(model.action_embeddings(torch.tensor([2, 4, 5])), dim=-1)
        logits = fused @ columns.t() / 0.07
    torch.testing.assert_close(out.logits_per_pair, logits)
    targets = torch.tensor([0, 1, 0, 1, 1, 2])
    torch.testing.assert_close(out.loss, image_action_loss(logits, targets))
    torch.testing.assert_close(out.loss_image_action, out.loss)
    assert out.i2a_accuracy.item() == (logits.argmax(1) == targets).float().mean().item()
    assert out.loss_text_image is None and out.t2i_accuracy is None


def test_temperature_starts_at_007_and_stays_in_range():
    model = make_model()
    assert model.temperature.item() == pytest.approx(0.07)
    feats = torch.randn(1, 4, 32)
    actions = torch.tensor([[1, 2, 3, 12]])
    with torch.no_grad():
        model.temperature.fill_(1000.0)
        assert model(image_embeds=feats, action_ids=actions).temperature.item() == 100.0  # clamped in forward
        model.clamp_temperature()
        assert model.temperature.item() == 100.0
        model.temperature.fill_(1e-4)
        model.clamp_temperature()
        assert model.temperature.item() == pytest.approx(0.01)
    # a training step that pushes the temperature out of range, then the clamp the loop calls
    model.train()
    with torch.no_grad():
        model.temperature.fill_(0.07)
    optimizer = torch.optim.SGD([model.temperature], lr=1e6)
    model(image_embeds=feats, action_ids=actions).loss.backward()
    optimizer.step()
    assert not 0.01 <= model.temperature.item() <= 100.0
    model.clamp_temperature()
    low, high = torch.tensor(0.01), torch.tensor(100.0)  # float32, as the parameter
    assert low <= model.temperature.detach() <= high


@pytest.mark.parametrize("alpha", [0.8, 0.3])
def test_triple_stage_weights_text_image_and_image_action(alpha):
    model = make_model(pretraining_stage="triple", triple_alpha=alpha)
    assert LiamConfig().triple_alpha == 0.8
    g = torch.Generator().manual_seed(2)
    pixels = torch.randn(3, 4, 3, 32, 32, generator=g)
    actions = torch.tensor([[2, 4, 5, 12], [3, 3, 4, 12], [0, 1, 6, 12]])
    ids = text_rows(3, 2)
    ids[2, 1] = 0  # padding row
    with torch.no_grad():
        out = model(pixel_values=pixels, action_ids=actions, input_ids=ids)
        torch.testing.assert_close(
            out.loss, (1 - alpha) * out.loss_text_image + alpha * out.loss_image_action
        )
        # the text-image part by hand: mean frame vs mean instruction embedding, CLIP's symmetric CE
        frames = model.get_image_features(pixels.flatten(0, 1)).view(3, 4, -1).mean(1)
        texts = torch.stack(
            [model.get_text_features(ids[b][(ids[b] != 0).any(-1)]).mean(0) for b in range(3)]
        )
        logits = model.clip.logit_scale.exp() * F.normalize(texts, dim=-1) @ F.normalize(frames, dim=-1).t()
        labels = torch.arange(3)
        expected = (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels)) / 2
    torch.testing.assert_close(out.logits_per_text, logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.loss_text_image, expected, rtol=1e-5, atol=1e-5)
    assert out.t2i_accuracy.item() == (logits.argmax(1) == labels).float().mean().item()
    assert out.i2a_accuracy is not None


def test_pretraining_trains_the_towers():
    model = make_model(pretraining_stage="triple").train()
    pixels = torch.randn(2, 3, 3, 32, 32)
    out = model(
        pixel_values=pixels, action_ids=torch.tensor([[2, 4, 12], [3, 5, 12]]), input_ids=text_rows(2, 1)
    )
    out.loss.backward()
    assert (
        model.clip.visual.conv1.weight.grad is not None and model.clip.token_embedding.weight.grad is not None
    )
    assert model.action_embeddings.weight.grad is not None and model.temperature.grad is not None


def test_stage1_trains_the_image_tower_fusion_and_action_embedding_only():
    model = make_model().train()
    out = model(pixel_values=torch.randn(2, 3, 3, 32, 32), action_ids=torch.tensor([[2, 4, 12], [3, 5, 12]]))
    out.loss.backward()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    # every trainable parameter gets a gradient (what DDP needs), the text tower is frozen
    assert trainable == {n for n, p in model.named_parameters() if p.grad is not None}
    assert "clip.visual.conv1.weight" in trainable and "fusion.conv.weight" in trainable
    assert not any(n.startswith("clip.") and not n.startswith("clip.visual.") for n in trainable)


def test_bad_pretraining_inputs_are_clear_errors():
    model = make_model(pretraining_stage="triple")
    with pytest.raises(
        ValueError, match=r"image_embeds \(B, T\) = \(1, 4\) but action_ids \(B, T\) = \(1, 3\)"
    ):
        model(image_embeds=torch.zeros(1, 4, 32), action_ids=torch.zeros(1, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="no image-action pair"):
        model(image_embeds=torch.zeros(1, 2, 32), action_ids=torch.tensor([[12, 13]]))
    with pytest.raises(ValueError, match="triple stage needs input_ids"):
        model(image_embeds=torch.zeros(1, 3, 32), action_ids=torch.tensor([[1, 2, 12]]))


def test_action_prediction_starts_from_the_pretraining_model(tmp_path):
    source = make_model()
    with torch.no_grad():
        source.action_embeddings.weight.add_(1.0)
        source.clip.visual.conv1.weight.add_(1.0)
    source.save_pretrained(tmp_path)
    for origin in (source, str(tmp_path)):
        model = LiamForActionPrediction.from_pretraining(origin, use_map=False)
        assert torch.equal(model.action_embeddings.weight, source.action_embeddings.weight)
        assert model.action_decoder.weight is model.action_embeddings.weight
        for key, value in source.clip.state_dict().items():
            assert torch.equal(model.clip.state_dict()[key], value), key
        assert model.config.use_map is False and model.clip_fingerprint() == source.clip_fingerprint()
        assert not any(p.requires_grad for p in model.clip.parameters())
    with pytest.raises(ValueError, match=r"action embedding has shape \(14, 32\).*\(14, 64\)"):
        LiamForActionPrediction.from_pretraining(source, hidden_size=64)


def test_contrastive_model_builds_from_open_clip_and_round_trips(tmp_path):
    model = LiamForContrastivePretraining.from_open_clip(
        "tiny", clip_model_config=copy.deepcopy(TINY_CLIP_CONFIG), hidden_size=32, num_attention_heads=4
    ).eval()
    feats = torch.randn(1, 4, 32)
    actions = torch.tensor([[1, 2, 3, 12]])
    model.save_pretrained(tmp_path)
    loaded = LiamForContrastivePretraining.from_pretrained(tmp_path).eval()
    with torch.no_grad():
        torch.testing.assert_close(
            loaded(image_embeds=feats, action_ids=actions).loss,
            model(image_embeds=feats, action_ids=actions).loss,
        )
        ids = text_rows(1, 2)[0]
        torch.testing.assert_close(
            loaded.get_text_features(ids), model.get_text_features(ids), rtol=0, atol=0
        )
