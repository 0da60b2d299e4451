"""The Decision Transformer's shapes, causality and token order, and the behaviour-cloning MLP: pure torch, no SUMO."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from dt.config import BCConfig, DTConfig
from dt.model import (HUMAN_WEIGHTS, BehaviourCloning, DecisionTransformer, KVCache, dropout, keep_mask,
                      split_humans, state_features, use_fused_kernels, window_mask, with_humans)
from dt.train import chunks, masked_mse
from sumo_bridge.errors import ConfigError

CFG = DTConfig(context_k=8, n_layer=2, n_head=2, n_embd=32, dropout=0.0, max_ep_len=100)
ENCODERS = {"flat": CFG, "vehicles": replace(CFG, state_encoder="vehicles", vehicle_embd=16, vehicle_heads=2)}


def inputs(b: int = 2, k: int = 8, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, k, 1, generator=g), torch.randn(b, k, CFG.input_dim, generator=g),
            torch.randn(b, k, CFG.n_slots, generator=g), torch.randint(0, 100, (b, k), generator=g))


@pytest.fixture(params=sorted(ENCODERS))
def model(request):
    """The model with each state encoder: every test of the token layout holds for both. Weights larger
    than at initialisation, so that every input's influence on a prediction is well above rounding."""
    torch.manual_seed(0)
    m = DecisionTransformer(ENCODERS[request.param]).eval()
    with torch.no_grad():
        for p in m.parameters():
            if p.dim() > 1:
                p.normal_(0.0, 0.1)
    return m


def test_shapes_and_action_range(model):
    pred = model(*inputs())
    assert pred.shape == (2, 8, 5)
    assert pred.abs().max() <= 1.5


def test_state_features_append_route_position_and_a_one_hot_status():
    x = state_features(torch.zeros(3, 5, 6), torch.tensor([[0, 1, 2, 1, 0]] * 3), torch.full((3, 5), 7.0))
    assert x.shape == (3, 50)
    assert x[0, 6].item() == 7.0 and x[0, 16].item() == 7.0
    assert x[0, 7:10].tolist() == [1, 0, 0] and x[0, 17:20].tolist() == [0, 1, 0] and x[0, 27:30].tolist() == [0, 0, 1]


def test_the_window_mask_is_causal_within_k_steps():
    assert window_mask(8, 8) is None  # within the context: plain causal attention
    m = window_mask(5, 2)
    assert m.shape == (15, 15)
    # the state token of step 3 (index 10) sees R_2, s_2, a_2, R_3 and itself, nothing of step 1 or later
    assert m[10].nonzero().flatten().tolist() == [6, 7, 8, 9, 10]


def test_a_sequence_longer_than_the_context_attends_within_a_sliding_window(model):
    # Each layer looks K steps back, so with 2 layers the prediction at step 19 depends on steps
    # 19 - 2(K-1) .. 19 and on nothing earlier. (Larger weights than at initialisation, so that an
    # influence two layers away is well above rounding.)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    base = list(inputs(b=2, k=20))
    first = 19 - 2 * (CFG.context_k - 1)
    pred = model(*base)[:, 19]

    def changed_at(step: int) -> torch.Tensor:
        x = [z.clone() for z in base]
        x[1][:, step] += 5.0
        return model(*x)[:, 19]

    assert torch.equal(pred, changed_at(first - 1))
    assert (pred - changed_at(first)).abs().max() > 1e-5


def test_the_kv_cached_step_reproduces_the_whole_sequence(model):
    r, s, a, t = inputs(b=3, k=25)
    full = model(r, s, a, t)
    cache = KVCache(CFG, slots=6)
    rows = torch.tensor([5, 0, 3])
    steps = []
    with torch.no_grad():
        for i in range(25):
            prev = a[:, i - 1] if i else torch.zeros(3, CFG.n_slots)
            steps.append(model.step(cache, rows, r[:, i], s[:, i], prev, t[:, i] * 0 + i))
    # the cached step uses step indices as timesteps, so the reference does too
    ref = model(r, s, a, torch.arange(25).repeat(3, 1))
    assert torch.allclose(torch.stack(steps, dim=1), ref, atol=1e-5)
    assert not torch.allclose(ref, full, atol=1e-4)  # the timesteps matter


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


@pytest.mark.parametrize("encoder", sorted(ENCODERS))
def test_an_action_chunk_starts_with_the_action_and_the_cached_step_reproduces_it(encoder):
    torch.manual_seed(0)
    m = DecisionTransformer(replace(ENCODERS[encoder], action_horizon=4)).eval()
    r, s, a, _ = inputs(b=3, k=12)
    t = torch.arange(12).repeat(3, 1)
    chunk = m(r, s, a, t, chunk=True)
    assert chunk.shape == (3, 12, 4, 5) and chunk.abs().max() <= 1.5
    assert torch.equal(chunk[:, :, 0], m(r, s, a, t))
    assert not torch.allclose(chunk[:, :, 0], chunk[:, :, 1], atol=1e-4)
    cache, rows = KVCache(m.cfg, slots=3), torch.arange(3)
    with torch.no_grad():
        steps = [m.step(cache, rows, r[:, i], s[:, i], a[:, i - 1] if i else torch.zeros(3, 5), t[:, i], chunk=True)
                 for i in range(12)]
    assert torch.allclose(torch.stack(steps, dim=1), chunk, atol=1e-5)
    with pytest.raises(ConfigError, match="action_horizon"):
        DTConfig(action_horizon=0)


def test_chunk_targets_are_the_actions_of_the_steps_ahead():
    x = torch.arange(2 * 7 * 5, dtype=torch.float32).view(2, 7, 5)
    c = chunks(x, 3)
    assert c.shape == (2, 5, 3, 5)
    assert all(torch.equal(c[:, t, h], x[:, t + h]) for t in range(5) for h in range(3))


def test_masked_loss_ignores_padding_and_slots_not_driving():
    pred, target = torch.zeros(1, 4, 5), torch.ones(1, 4, 5)
    target[0, 2:] = 100.0
    target[0, :, 4] = 50.0
    mask = torch.tensor([[1.0, 1.0, 0.0, 0.0]]).unsqueeze(-1) * torch.tensor([1.0, 1, 1, 1, 0])
    assert masked_mse(pred, target, mask).item() == pytest.approx(1.0)


@pytest.mark.parametrize("encoder", sorted(ENCODERS))
def test_a_tiny_dataset_is_overfit_to_near_zero_loss(encoder):
    torch.manual_seed(0)
    m = DecisionTransformer(ENCODERS[encoder]).train()
    r, s, a, t = inputs(b=4)
    a = torch.tanh(a)  # reachable targets inside the +-1.5 output range
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    mask = torch.ones(4, 8, 5)
    for _ in range(400):
        loss = masked_mse(m(r, s, a, t), a, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 1e-3


def test_without_past_actions_the_action_inputs_change_nothing():
    torch.manual_seed(0)
    m = DecisionTransformer(DTConfig(context_k=8, n_layer=2, n_head=2, n_embd=32, dropout=0.0, max_ep_len=100,
                                     past_actions=False)).eval()
    r, s, a, t = inputs()
    assert torch.equal(m(r, s, a, t), m(r, s, a + 5.0, t))
    cache = KVCache(m.cfg, slots=2)
    with torch.no_grad():
        first = m.step(cache, torch.tensor([0, 1]), r[:, 0], s[:, 0], a[:, 0] * 0, torch.zeros(2, dtype=torch.long))
    assert torch.allclose(first, m(r[:, :1], s[:, :1], a[:, :1], torch.zeros(2, 1, dtype=torch.long))[:, 0], atol=1e-6)


def test_the_vehicle_encoder_treats_every_slot_alike():
    # Permuting the slots of every state permutes the predicted accelerations the same way (the flat
    # encoder, one weight per slot and feature, does not).
    perm = torch.tensor([3, 0, 4, 1, 2])
    r, s, a, t = inputs()
    features, humans = split_humans(s, 5)
    s_perm = with_humans(features.view(2, 8, 5, -1)[:, :, perm].reshape(2, 8, -1), humans[..., perm])
    for name, equivariant in (("vehicles", True), ("flat", False)):
        torch.manual_seed(0)
        m = DecisionTransformer(replace(ENCODERS[name], past_actions=False)).eval()
        with torch.no_grad():
            for p in m.parameters():
                p.normal_(0.0, 0.3)
        same = torch.allclose(m(r, s_perm, a, t), m(r, s, a, t)[..., perm], atol=1e-5)
        assert same == equivariant, name


def test_an_unknown_state_encoder_is_refused():
    with pytest.raises(ConfigError, match="state_encoder"):
        DTConfig(state_encoder="graph")
    with pytest.raises(ConfigError, match="vehicle_embd"):
        DTConfig(state_encoder="vehicles", vehicle_embd=30, vehicle_heads=4)


def test_dropout_zeroes_a_share_p_and_keeps_the_mean():
    torch.manual_seed(0)
    x = torch.ones(400_001)  # not a multiple of the four decisions per random draw
    y = dropout(x, 0.1, training=True)
    assert y.shape == x.shape
    assert abs(float((y == 0).float().mean()) - 0.1) < 0.003  # 6 standard errors
    assert torch.allclose(y[y != 0], torch.tensor(1 / 0.9))
    assert abs(float(y.mean()) - 1.0) < 0.005
    assert torch.equal(dropout(x, 0.1, training=False), x)


def test_dropout_masks_follow_the_seed_and_differ_between_draws():
    torch.manual_seed(3)
    a, b = keep_mask((4, 7, 9), 0.5, torch.device("cpu")), keep_mask((4, 7, 9), 0.5, torch.device("cpu"))
    torch.manual_seed(3)
    assert torch.equal(a, keep_mask((4, 7, 9), 0.5, torch.device("cpu")))
    assert not torch.equal(a, b)


@pytest.mark.parametrize("steps", [8, 20])
def test_the_training_attention_path_computes_what_the_fused_one_does(steps):
    # Training with dropout takes the explicit attention path (it forms the weights to drop them);
    # with a dropout that drops nothing (p rounds to 0) it must give the model's evaluation output,
    # within the causal window (8 steps) and the sliding one (20).
    torch.manual_seed(0)
    m = DecisionTransformer(replace(CFG, dropout=1e-9))
    with torch.no_grad():
        for p in m.parameters():
            if p.dim() > 1:
                p.normal_(0.0, 0.1)
    x = inputs(b=2, k=steps)
    train_out = m.train()(*x)
    assert torch.allclose(train_out, m.eval()(*x), atol=1e-5)


@pytest.mark.parametrize("steps", [8, 20])
def test_the_fused_kernels_of_the_cuda_path_drop_out_in_training_and_change_nothing_in_evaluation(steps):
    # The CUDA path (torch's dropout kernels, the attention through SDPA with dropout_p), run on the CPU.
    torch.manual_seed(0)
    plain = DecisionTransformer(replace(CFG, dropout=0.3))
    fused = use_fused_kernels(DecisionTransformer(replace(CFG, dropout=0.3)))
    fused.load_state_dict(plain.state_dict())
    assert all(m.fused for m in fused.modules() if hasattr(type(m), "fused")) and not plain.blocks[0].attn.fused
    x = inputs(b=2, k=steps)
    assert torch.equal(fused.eval()(*x), plain.eval()(*x))
    torch.manual_seed(1)
    a = fused.train()(*x)
    torch.manual_seed(1)
    assert torch.equal(a, fused(*x))  # seeded like any torch kernel
    assert not torch.allclose(a, fused(*x))  # and a fresh mask each draw
    y = dropout(torch.ones(200_000), 0.3, training=True, fused=True)
    assert abs(float((y == 0).float().mean()) - 0.3) < 0.005 and abs(float(y.mean()) - 1.0) < 0.01


def test_behaviour_cloning_steps_compute_what_it_computes_on_the_whole_episode():
    cfg = BCConfig(history_steps=4, hidden=32, layers=2, dropout=0.0)
    m = BehaviourCloning(cfg).eval()
    states = torch.randn(3, 12, cfg.input_dim)
    whole = m(None, states, None, None)
    cache, rows = m.new_cache(3), torch.arange(3)
    stepped = torch.stack([m.step(cache, rows, None, states[:, t], None, None) for t in range(12)], dim=1)
    assert torch.allclose(stepped, whole, atol=1e-6)
    assert whole.abs().max() <= cfg.accel_limit_mps2
    # it sees exactly its history: a state older than that changes nothing at step t
    changed = states.clone()
    changed[:, 2] += 5.0
    later = m(None, changed, None, None)
    assert torch.equal(later[:, 6:], whole[:, 6:]) and not torch.allclose(later[:, 2:6], whole[:, 2:6])
    assert m(None, states, None, None, chunk=True).shape == (3, 12, 1, cfg.n_slots)


def test_bad_bc_values_are_refused():
    with pytest.raises(ConfigError, match="bc.history_steps"):
        BCConfig(history_steps=0)
    with pytest.raises(ConfigError, match="bc.dropout"):
        BCConfig(dropout=1.0)


def _with_flags(s: torch.Tensor, flags: torch.Tensor) -> torch.Tensor:
    return with_humans(split_humans(s, CFG.n_slots)[0], flags.expand(*s.shape[:-1], CFG.n_slots))


@pytest.mark.parametrize("kind", ["flat", "vehicles", "bc"])
def test_the_human_flags_are_read_only_through_their_own_weights_which_start_at_zero(kind):
    torch.manual_seed(0)
    m = (BehaviourCloning(BCConfig(history_steps=4, hidden=32, layers=2, dropout=0.0)) if kind == "bc"
         else DecisionTransformer(ENCODERS[kind])).eval()
    (name,) = [n for n, _ in m.named_parameters() if n in HUMAN_WEIGHTS]
    assert [n for n, _ in m.named_parameters()][-1] == name  # last: the optimiser's order is as without it
    r, s, a, t = inputs()
    nobody, somebody = _with_flags(s, torch.zeros(5)), _with_flags(s, torch.tensor([1.0, 0, 0, 1, 0]))
    with torch.no_grad():
        assert torch.equal(m(r, nobody, a, t), m(r, somebody, a, t))
        m.human.weight.normal_(0.0, 0.5)
        assert not torch.allclose(m(r, nobody, a, t), m(r, somebody, a, t))


def test_without_human_drivers_the_flag_weights_get_no_gradient():
    m = DecisionTransformer(CFG)
    r, s, a, t = inputs()
    ((m(r, _with_flags(s, torch.zeros(5)), a, t) - a) ** 2).mean().backward()
    assert torch.count_nonzero(m.human.weight.grad) == 0
    assert torch.count_nonzero(m.embed_state.weight.grad) > 0
