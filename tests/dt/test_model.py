"""The Decision Transformer's shapes, causality and token order: pure torch, no SUMO."""
from __future__ import annotations

import pytest
import torch

from dt.model import DecisionTransformer, DTConfig, state_features
from dt.train import masked_mse

CFG = DTConfig(context_k=8, n_layer=2, n_head=2, n_embd=32, dropout=0.0, max_ep_len=100)


def inputs(b: int = 2, k: int = 8, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, k, 1, generator=g), torch.randn(b, k, CFG.state_dim, generator=g),
            torch.randn(b, k, CFG.n_slots, generator=g), torch.randint(0, 100, (b, k), generator=g))


@pytest.fixture
def model():
    torch.manual_seed(0)
    return DecisionTransformer(CFG).eval()


def test_shapes_and_action_range(model):
    pred = model(*inputs())
    assert pred.shape == (2, 8, 5)
    assert pred.abs().max() <= 1.5


def test_state_features_append_a_one_hot_status():
    x = state_features(torch.zeros(3, 5, 6), torch.tensor([[0, 1, 2, 1, 0]] * 3))
    assert x.shape == (3, 45)
    assert x[0, 6:9].tolist() == [1, 0, 0] and x[0, 15:18].tolist() == [0, 1, 0] and x[0, 24:27].tolist() == [0, 0, 1]


@pytest.mark.parametrize("which", [0, 1, 2], ids=["return", "state", "action"])
def test_a_later_token_leaves_every_earlier_prediction_unchanged(model, which):
    base = list(inputs())
    t = 4
    changed = [x.clone() for x in base]
    changed[which][:, t] += 5.0
    a, b = model(*base), model(*changed)
    # return-to-go and state of step t come before the state token t; the action of step t after it
    first_affected = t if which in (0, 1) else t + 1
    assert torch.allclose(a[:, :first_affected], b[:, :first_affected], atol=1e-6)
    assert not torch.allclose(a[:, first_affected:], b[:, first_affected:], atol=1e-4)


def test_tokens_are_interleaved_per_step_not_grouped_by_kind(model):
    # With tokens grouped as (R_1..R_K, s_1..s_K, a_1..a_K), the prediction at step 2 could not see a_1
    # and the one at step 1 would see R_K. Interleaved (R_1, s_1, a_1, R_2, ...), the opposite holds.
    base = list(inputs())
    act = [x.clone() for x in base]
    act[2][:, 0] += 5.0
    assert not torch.allclose(model(*base)[:, 1], model(*act)[:, 1], atol=1e-4)
    ret = [x.clone() for x in base]
    ret[0][:, -1] += 5.0
    assert torch.allclose(model(*base)[:, 0], model(*ret)[:, 0], atol=1e-6)


def test_masked_loss_ignores_padding():
    pred, target = torch.zeros(1, 4, 5), torch.ones(1, 4, 5)
    target[0, 2:] = 100.0
    mask = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    assert masked_mse(pred, target, mask).item() == pytest.approx(1.0)


def test_a_tiny_dataset_is_overfit_to_near_zero_loss():
    torch.manual_seed(0)
    m = DecisionTransformer(CFG).train()
    r, s, a, t = inputs(b=4)
    a = torch.tanh(a)  # reachable targets inside the +-1.5 output range
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    mask = torch.ones(4, 8)
    for _ in range(400):
        loss = masked_mse(m(r, s, a, t), a, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 1e-3
