"""The fusion Transformer's dropout.

Its faster CPU mask keeps F.dropout's contract, and training through the explicit attention path computes
what SDPA computes.
"""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_liam_config
from liam_hf.modeling import modeling_liam
from liam_hf.modeling.modeling_liam import LiamDropout, LiamForActionPrediction, dropout
from test_modeling import episode


def test_drops_the_asked_fraction_and_keeps_the_expectation():
    torch.manual_seed(0)
    x = torch.ones(1_000_000)
    y = dropout(x, 0.1, training=True)
    dropped = float((y == 0).float().mean())
    assert abs(dropped - 0.1) < 4 * (0.1 * 0.9 / x.numel()) ** 0.5  # within 4 sigma of a Bernoulli(0.1)
    kept = y[y != 0]
    assert torch.allclose(kept, torch.full_like(kept, 65536 / (65536 - 6554)))  # 1 / (1 - 6554 / 2**16)
    assert abs(float(y.mean()) - 1.0) < 2e-3


def test_the_seed_repeats_the_mask_and_another_seed_changes_it():
    x = torch.randn(4, 50, 32)
    torch.manual_seed(3)
    a = dropout(x, 0.3, training=True)
    torch.manual_seed(3)
    b = dropout(x, 0.3, training=True)
    c = dropout(x, 0.3, training=True)  # the generator moved on
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_gradient_is_the_scaled_mask_and_dtype_is_kept():
    torch.manual_seed(0)
    x = torch.rand(8, 64) + 0.5  # no zeros, so the output's zeros are the dropped elements
    x.requires_grad_(True)
    y = dropout(x, 0.25, training=True)
    y.sum().backward()
    assert torch.equal(x.grad, (y != 0).float() * (4 / 3))
    assert dropout(torch.ones(16, dtype=torch.bfloat16), 0.5, training=True).dtype == torch.bfloat16


@pytest.mark.parametrize("p", [0.0, 0.1, 1.0])
def test_evaluation_is_the_identity_and_edge_rates_match_torch(p):
    x = torch.randn(32, 16)
    assert dropout(x, p, training=False) is x
    assert torch.equal(LiamDropout(p).eval()(x), x)
    if p == 1.0:  # every element dropped, as F.dropout
        assert torch.equal(dropout(x, p, training=True), torch.zeros_like(x))


def test_training_attention_path_equals_sdpa_when_nothing_is_dropped(monkeypatch):
    """With attention dropout on, CPU training runs the explicit softmax: without the mask it equals SDPA."""
    torch.manual_seed(0)
    model = LiamForActionPrediction(
        tiny_liam_config(dropout=0.0, adapter_dropout=0.0, attention_dropout=0.2, initializer_range=0.2)
    )
    ep = episode(batch=2, steps=5)
    with torch.no_grad():
        expected = model.eval()(**ep).action_logits  # SDPA
        dropped = model.train()(**ep).action_logits
    monkeypatch.setattr(modeling_liam, "dropout", lambda x, p, training: x)
    with torch.no_grad():
        kept = model.train()(**ep).action_logits  # the explicit path, every weight kept
    torch.testing.assert_close(kept, expected, rtol=0, atol=1e-5)
    assert (dropped - expected).abs().max() > 1e-3  # the dropout did reach the attention weights
