"""Training samples/s of dt.model against transformers' DecisionTransformerModel at the same size, on
the same batches, in one run (alternating rounds).

Each model runs in float32 and under bf16 autocast; `intersect train` uses bf16 autocast on a CPU with
bf16 instructions (train.precision: auto), so the headline ratio is dt.model as it trains against
transformers out of the box (float32); the like-for-like ratios are printed as well.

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

    ref = DecisionTransformerConfig(state_dim=cfg.input_dim, act_dim=cfg.n_slots, hidden_size=cfg.n_embd,
                                    n_layer=cfg.n_layer, n_head=cfg.n_head, n_inner=4 * cfg.n_embd,
                                    max_ep_len=cfg.max_ep_len, n_positions=3 * cfg.context_k,
                                    resid_pdrop=cfg.dropout, embd_pdrop=cfg.dropout, attn_pdrop=cfg.dropout,
                                    action_tanh=True)
    return DecisionTransformerModel(ref)


def batches(cfg, batch: int, count: int, seed: int = 0, steps: int | None = None):
    """`count` batches of random inputs of `steps` time steps (default: the context K)."""
    g = torch.Generator().manual_seed(seed)
    k = steps or cfg.context_k
    return [(torch.randn(batch, k, 1, generator=g), torch.randn(batch, k, cfg.input_dim, generator=g),
             torch.tanh(torch.randn(batch, k, cfg.n_slots, generator=g)), torch.randint(0, 500, (batch, k), generator=g))
            for _ in range(count)]


def step_ours(model, opt, b, bf16: bool) -> None:
    r, s, a, t = b
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        pred = model(r, s, a, t)
    loss = ((pred.float() - a) ** 2).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def step_reference(model, opt, b, bf16: bool) -> None:
    r, s, a, t = b
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(states=s, actions=a, rewards=torch.zeros_like(r), returns_to_go=r, timesteps=t,
                    attention_mask=torch.ones(t.shape), return_dict=True)
    loss = ((out.action_preds.float() * 1.5 - a) ** 2).mean()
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
    sides = {}
    for precision in ("fp32", "bf16"):
        sides[f"dt.model {precision}"] = (DecisionTransformer(cfg).train(), step_ours, precision == "bf16")
        sides[f"transformers {precision}"] = (make_reference(cfg).train(), step_reference, precision == "bf16")
    opts = {name: torch.optim.AdamW(m.parameters(), lr=1e-4) for name, (m, _, _) in sides.items()}
    data = batches(cfg, batch, args.steps)
    for name, (m, fn, bf16) in sides.items():
        fn(m, opts[name], data[0], bf16)  # warm-up
    seconds = {name: 0.0 for name in sides}
    for _ in range(args.rounds):
        for name, (m, fn, bf16) in sides.items():
            start = time.perf_counter()
            for b in data:
                fn(m, opts[name], b, bf16)
            seconds[name] += time.perf_counter() - start
    samples = args.rounds * args.steps * batch
    print(f"model: K={cfg.context_k} layers={cfg.n_layer} heads={cfg.n_head} dim={cfg.n_embd}, batch {batch}, "
          f"torch threads {torch.get_num_threads()}")
    for name in sides:
        print(f"{name:18s} {samples / seconds[name]:9.1f} samples/s  {seconds[name] / (args.rounds * args.steps):.3f} s/step")
    for ours, ref in (("bf16", "fp32"), ("fp32", "fp32"), ("bf16", "bf16")):
        ratio = seconds[f"transformers {ref}"] / seconds[f"dt.model {ours}"]
        print(f"ratio dt.model {ours} / transformers {ref}: {ratio:.2f}")


if __name__ == "__main__":
    main()
