"""A Decision Transformer (Chen et al. 2021) for accelerations of every vehicle slot, in one file.

Per time step three tokens, interleaved as (return-to-go, state, action), each embedded linearly, plus
a learned timestep embedding and a LayerNorm; causal GPT-2 style pre-LayerNorm blocks on torch's
scaled_dot_product_attention; the next action is read from the state token through tanh, scaled to
the acceleration limit.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from sumo_bridge.errors import ConfigError


@dataclass(frozen=True)
class DTConfig:
    """Model size and inputs; the paper's is context_k=30, n_layer=12, n_head=8, n_embd=128."""

    context_k: int = 20
    """Time steps in the context window (3 tokens each)."""
    n_layer: int = 3
    n_head: int = 4
    n_embd: int = 128
    dropout: float = 0.1
    max_ep_len: int = 1500
    """Largest time step index the timestep embedding knows (150 s at 0.1 s)."""
    n_slots: int = 5
    """Vehicle slots in a state; an action is one acceleration per slot."""
    accel_limit_mps2: float = 1.5

    def __post_init__(self) -> None:
        for name in ("context_k", "n_layer", "n_head", "n_embd", "max_ep_len", "n_slots"):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ConfigError(f"model.n_embd ({self.n_embd}) must be a multiple of model.n_head ({self.n_head})")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"model.dropout must be in [0, 1), got {self.dropout}")

    @property
    def state_dim(self) -> int:
        """Per slot: the paper's 6 state values plus a one-hot status (waiting, driving, left)."""
        return self.n_slots * 9


class SelfAttention(nn.Module):
    def __init__(self, cfg: DTConfig) -> None:
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.dropout = cfg.dropout
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape  # (B, 3K, C)
        q, k, v = self.qkv(x).split(c, dim=2)
        q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))  # (B, nh, T, hs)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0, is_causal=True)
        y = y.transpose(1, 2).contiguous().view(b, t, c)  # (B, T, C)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LayerNorm transformer block, as in GPT-2."""

    def __init__(self, cfg: DTConfig) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.n_embd), nn.LayerNorm(cfg.n_embd)
        self.attn = SelfAttention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.n_embd, 4 * cfg.n_embd), nn.GELU(),
                                 nn.Linear(4 * cfg.n_embd, cfg.n_embd), nn.Dropout(cfg.dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class DecisionTransformer(nn.Module):
    def __init__(self, cfg: DTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.n_embd
        self.embed_return = nn.Linear(1, d)
        self.embed_state = nn.Linear(cfg.state_dim, d)
        self.embed_action = nn.Linear(cfg.n_slots, d)
        self.embed_timestep = nn.Embedding(cfg.max_ep_len, d)
        self.embed_ln = nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.predict_action = nn.Linear(d, cfg.n_slots)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, returns: torch.Tensor, states: torch.Tensor, actions: torch.Tensor,
                timesteps: torch.Tensor) -> torch.Tensor:
        """returns (B, K, 1), states (B, K, state_dim), actions (B, K, n_slots), timesteps (B, K) ->
        predicted actions (B, K, n_slots): entry t is read from the token of state t, so it sees
        returns and states up to t and actions before t only."""
        b, k = states.shape[:2]
        time_emb = self.embed_timestep(timesteps.clamp(0, self.cfg.max_ep_len - 1))  # (B, K, C)
        tokens = torch.stack([self.embed_return(returns) + time_emb, self.embed_state(states) + time_emb,
                              self.embed_action(actions) + time_emb], dim=2)  # (B, K, 3, C)
        x = self.drop(self.embed_ln(tokens.reshape(b, 3 * k, -1)))  # (B, 3K, C): R_1, s_1, a_1, R_2, ...
        for block in self.blocks:
            x = block(x)
        x = self.ln_f(x).reshape(b, k, 3, -1)  # (B, K, 3, C)
        return torch.tanh(self.predict_action(x[:, :, 1])) * self.cfg.accel_limit_mps2

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def state_features(states: torch.Tensor, status: torch.Tensor) -> torch.Tensor:
    """(..., n_slots, 6) states and (..., n_slots) status -> (..., n_slots * 9) model input, before
    normalisation: the 6 values then a one-hot status per slot."""
    status = torch.as_tensor(status, dtype=torch.long)
    onehot = F.one_hot(status.clamp(0, 2), 3).to(torch.float32)
    x = torch.cat([torch.as_tensor(states, dtype=torch.float32), onehot], dim=-1)
    return x.flatten(-2)

