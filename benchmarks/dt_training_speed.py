"""Training samples/s of dt.model against transformers' DecisionTransformerModel at the same size, on
the same batches, in one run (alternating rounds).

Usage: python benchmarks/dt_training_speed.py [--config experiments/dt_cpu.yaml] [--steps 30] [--rounds 4]

Needs the benchmark extra: pip install -c constraints.txt -e '.[bench]' (transformers, no second torch).
Both models get the same inputs and targets, AdamW with the same settings, and one optimiser step per
batch; only the model differs.
"""
from __future__ import annotations

import argparse
import time

import torch

from dt.model import DecisionTransformer
from experiments.config import load_experiment


def make_reference(cfg):
    from transformers import DecisionTransformerConfig, DecisionTransformerModel

    ref = DecisionTransformerConfig(state_dim=cfg.state_dim, act_dim=cfg.n_slots, hidden_size=cfg.n_embd,
                                    n_layer=cfg.n_layer, n_head=cfg.n_head, n_inner=4 * cfg.n_embd,
                                    max_ep_len=cfg.max_ep_len, n_positions=3 * cfg.context_k,
                                    resid_pdrop=cfg.dropout, embd_pdrop=cfg.dropout, attn_pdrop=cfg.dropout,
                                    action_tanh=True)
    return DecisionTransformerModel(ref)


def batches(cfg, batch: int, count: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    k = cfg.context_k
    return [(torch.randn(batch, k, 1, generator=g), torch.randn(batch, k, cfg.state_dim, generator=g),
             torch.tanh(torch.randn(batch, k, cfg.n_slots, generator=g)), torch.randint(0, 500, (batch, k), generator=g))
            for _ in range(count)]


def step_ours(model, opt, b) -> None:
    r, s, a, t = b
    loss = ((model(r, s, a, t) - a) ** 2).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def step_reference(model, opt, b) -> None:
    r, s, a, t = b
    out = model(states=s, actions=a, rewards=torch.zeros_like(r), returns_to_go=r, timesteps=t,
                attention_mask=torch.ones(t.shape), return_dict=True)
    loss = ((out.action_preds * 1.5 - a) ** 2).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default="experiments/dt_cpu.yaml")
    p.add_argument("--steps", type=int, default=30, help="steps per side per round")
    p.add_argument("--rounds", type=int, default=4)
    args = p.parse_args()
    exp = load_experiment(args.config)
    cfg, batch = exp.model, exp.train.batch_size
    torch.manual_seed(0)
    ours, ref = DecisionTransformer(cfg).train(), make_reference(cfg).train()
    sides = {"dt.model": (ours, step_ours), "transformers": (ref, step_reference)}
    opts = {name: torch.optim.AdamW(m.parameters(), lr=1e-4) for name, (m, _) in sides.items()}
    data = batches(cfg, batch, args.steps)
    for name, (m, fn) in sides.items():
        fn(m, opts[name], data[0])  # warm-up
    seconds = {name: 0.0 for name in sides}
    for _ in range(args.rounds):
        for name, (m, fn) in sides.items():
            start = time.perf_counter()
            for b in data:
                fn(m, opts[name], b)
            seconds[name] += time.perf_counter() - start
    samples = args.rounds * args.steps * batch
    print(f"model: K={cfg.context_k} layers={cfg.n_layer} heads={cfg.n_head} dim={cfg.n_embd}, batch {batch}, "
          f"torch threads {torch.get_num_threads()}")
    for name in sides:
        print(f"{name:13s} {samples / seconds[name]:9.1f} samples/s  {seconds[name] / (args.rounds * args.steps):.3f} s/step")
    print(f"ratio dt.model / transformers: {seconds['transformers'] / seconds['dt.model']:.2f}")


if __name__ == "__main__":
    main()
