"""Seconds per Decision Transformer training step with dropout as `dt.model` does it against the way it
did before, in one run (alternating rounds).

Now: masks from `keep_mask` (15-bit slices of 64-bit random integers, four decisions per draw) applied
with `torch.where`, the attention's 1/sqrt(d) on the queries and dropout's 1/(1-p) on the attention
output. Before: one uniform draw per element (`rand_like(x) >= p`), `x * keep / (1 - p)`, both
scalings on the attention weights. "draw only" is the current code with one draw per element.

Usage: python benchmarks/dt_dropout_speed.py [--config experiments/dt_cpu.yaml] [--steps 20] [--rounds 3]

Every side trains the same model size on the same random batches as long as the config's training
sequences (`train.sequence_steps`), with dt_training_speed's step (AdamW, squared error), under the
precision `intersect train` picks (train.precision); only dropout differs.
"""
from __future__ import annotations

import argparse
import time

import torch

import dt.model
from dt.config import window_steps
from dt.model import DecisionTransformer
from dt.train import uses_bf16
from dt_training_speed import batches, step_ours  # this folder is on sys.path when run as a script
from experiments.config import load_experiment


def per_element_mask(shape: torch.Size, p: float, device: torch.device) -> torch.Tensor:
    """One uniform draw per decision."""
    return torch.rand(shape, device=device) >= p


def dropout_before(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    if not training or p == 0.0:
        return x
    return x * (torch.rand_like(x) >= p) / (1.0 - p)


def attention_before(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """SelfAttention.forward's training path as it was (the evaluation path is not timed here)."""
    b, t, c = x.shape
    q, k, v = self.qkv(x).split(c, dim=2)
    q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))
    att = (q @ k.transpose(-2, -1)) * (1.0 / (k.shape[-1] ** 0.5))
    allowed = torch.ones(t, t, dtype=torch.bool, device=x.device).tril() if mask is None else mask
    att = dropout_before(att.masked_fill(~allowed, float("-inf")).softmax(dim=-1), self.p_drop, True)
    y = (att @ v).transpose(1, 2).contiguous().view(b, t, c)
    return dropout_before(self.proj(y), self.p_drop, self.training)


SIDES = {"now": (dt.model.keep_mask, dt.model.dropout, dt.model.SelfAttention.forward),
         "draw only": (per_element_mask, dt.model.dropout, dt.model.SelfAttention.forward),
         "before": (dt.model.keep_mask, dropout_before, attention_before)}


def use(side: str) -> None:
    dt.model.keep_mask, dt.model.dropout, dt.model.SelfAttention.forward = SIDES[side]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default="experiments/dt_cpu.yaml")
    p.add_argument("--steps", type=int, default=20, help="training steps per side per round")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    exp = load_experiment(args.config)
    cfg = exp.model
    seq = window_steps(cfg, exp.train) - cfg.action_horizon + 1  # the positions a training step predicts
    bf16 = uses_bf16(torch.device("cpu"), exp.train.precision)
    torch.manual_seed(0)
    models = {name: DecisionTransformer(cfg).train() for name in SIDES}
    opts = {name: torch.optim.AdamW(m.parameters(), lr=1e-4) for name, m in models.items()}
    data = batches(cfg, exp.train.batch_size, args.steps, steps=seq)
    seconds = {name: 0.0 for name in models}
    try:
        for round_ in range(args.rounds + 1):  # round 0 warms up
            for name, model in models.items():
                use(name)
                start = time.perf_counter()
                for b in data:
                    step_ours(model, opts[name], b, bf16)
                if round_:
                    seconds[name] += time.perf_counter() - start
    finally:
        use("now")
    n = args.rounds * args.steps
    print(f"model: K={cfg.context_k} layers={cfg.n_layer} heads={cfg.n_head} dim={cfg.n_embd} dropout={cfg.dropout}, "
          f"batch {exp.train.batch_size} x {seq} steps, torch threads {torch.get_num_threads()}")
    for name in models:
        print(f"{name:10s} {seconds[name] / n:.3f} s/step  ratio to now {seconds[name] / seconds['now']:.2f}")


if __name__ == "__main__":
    main()
