"""A Decision Transformer (Chen et al. 2021) for accelerations of every vehicle slot, in one file, and
the behaviour-cloning MLP it is compared with.

Per time step three tokens, interleaved as (return-to-go, state, action), each embedded linearly, plus
a learned timestep embedding and a LayerNorm; causal GPT-2 style pre-LayerNorm blocks; the next action
is read from the state token through tanh, scaled to the acceleration limit.

`BehaviourCloning` maps the states of the last `history_steps` steps (no returns, no actions) through
an MLP to the same accelerations; it trains on the same windows with the same loss and rolls out
through the same policy, so the two differ in the model alone.

Attention is causal within a sliding window of `context_k` steps: a token of step t sees the tokens of
steps t-K+1 .. t that precede it. On a window of K steps that is plain causal attention; on a longer
training sequence it is the same rule, so a rollout that keeps the keys and values of the last K steps
(`step`) computes exactly what the model computes on the whole episode.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dt.config import BC_KIND, DT_KIND, FEATURES_PER_SLOT, BCConfig, DTConfig

HUMAN_WEIGHTS = ("human.weight",)
"""The weights that read the human flags (`HumanFlags`)."""
NO_STEP = -(1 << 30)
"""Step index of an empty key/value cache entry: outside every window."""
DROPOUT_BITS = 15
"""Random bits per dropout decision (p is rounded to a multiple of 2^-15)."""


def dropout(x: torch.Tensor, p: float, training: bool, fused: bool = False) -> torch.Tensor:
    """Inverted dropout: each element kept with probability 1 - p and scaled by 1 / (1 - p), as
    F.dropout does, with the mask of `keep_mask` (with `fused`, F.dropout itself)."""
    if not training or p == 0.0:
        return x
    if fused:
        return F.dropout(x, p, training=True)
    return torch.where(keep_mask(x.shape, p, x.device), x, 0.0) * (1.0 / (1.0 - p))


def use_fused_kernels(model: nn.Module, on: bool = True) -> nn.Module:
    """Train with torch's own dropout kernels: F.dropout, and the attention through
    scaled_dot_product_attention with its dropout_p (on CUDA a fused kernel that never forms the
    weights). `keep_mask`'s trick pays only on a CPU, whose generator draws one number at a time;
    `dt.train` turns these on for a CUDA device, and a test runs them on the CPU."""
    for m in model.modules():
        if isinstance(m, (SelfAttention, Block, DecisionTransformer)):
            m.fused = on
    return model


def keep_mask(shape: torch.Size, p: float, device: torch.device) -> torch.Tensor:
    """Boolean tensor of `shape`, each element True with probability 1 - p (p rounded to 2^-15). The
    decisions are 15 bits each of 64-bit random integers, four per draw: the CPU generator draws one
    number at a time on one core, so one draw per element (`rand_like`) made the masks, the attention
    weights' above all, the largest single cost of a CPU training step (`benchmarks/dt_dropout_speed.py`
    times both; docs/performance.md)."""
    n = math.prod(shape)
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_()  # bits 0-62 random
    bits = words.view(torch.int16)[:n].view(shape) & ((1 << DROPOUT_BITS) - 1)
    return bits >= round(p * (1 << DROPOUT_BITS))


def window_mask(n_steps: int, k: int, device: torch.device | None = None) -> torch.Tensor | None:
    """(3n, 3n) boolean attention mask (True: may attend) of the sliding window, or None where it is
    plain causal attention (n <= k)."""
    if n_steps <= k:
        return None
    idx = torch.arange(3 * n_steps, device=device)
    step = idx // 3
    return (idx[None, :] <= idx[:, None]) & (step[None, :] > step[:, None] - k)


class SelfAttention(nn.Module):
    fused = False
    """Dropout by torch's kernels (`use_fused_kernels`)."""

    def __init__(self, n_embd: int, n_head: int, p_drop: float) -> None:
        super().__init__()
        self.n_head = n_head
        self.qkv = nn.Linear(n_embd, 3 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)
        self.p_drop = p_drop

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x (B, T, C); mask None (causal) or boolean (T, T), True where a token may attend."""
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))  # (B, nh, T, hs)
        if self.training and self.p_drop > 0 and not self.fused:  # dropout on the weights: formed explicitly
            att = (q * (1.0 / (k.shape[-1] ** 0.5))) @ k.transpose(-2, -1)  # (B, nh, T, T)
            allowed = torch.ones(t, t, dtype=torch.bool, device=x.device).tril() if mask is None else mask
            att = att.masked_fill(~allowed, float("-inf")).softmax(dim=-1)
            # dropout's 1 / (1 - p) applied to the (T/hs times smaller) output instead of the weights
            y = (torch.where(keep_mask(att.shape, self.p_drop, x.device), att, 0.0) @ v) * (1.0 / (1.0 - self.p_drop))
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=mask is None,
                                               dropout_p=self.p_drop if self.training else 0.0)
        y = y.transpose(1, 2).contiguous().view(b, t, c)  # (B, T, C)
        return dropout(self.proj(y), self.p_drop, self.training, self.fused)

    def step(self, x: torch.Tensor, mask: torch.Tensor, keys_t: torch.Tensor, values: torch.Tensor,
             rows: torch.Tensor, pos: torch.Tensor, every_row: bool, last_only: bool) -> torch.Tensor:
        """New tokens x (b, 3, C) of cache rows `rows`: their keys and values go into the ring at `pos`
        (b, 3) (keys transposed: (slots, nh, hs, M); values (slots, nh, M, hs)), then they attend over
        the ring under the additive `mask` (b, 1, 3, M). With `last_only` only the newest token attends
        and its output (b, 1, C) is returned. The attention is written out: for 1-3 queries against
        3K + 2 keys that is faster on a CPU than scaled_dot_product_attention's kernel, the more so with
        the keys stored transposed (benchmarks/dt_rollout_speed.py times it against the kernel)."""
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        shape = (b, t, self.n_head, c // self.n_head)
        keys_t[rows[:, None], :, :, pos], values[rows[:, None], :, pos] = k.view(shape), v.view(shape)
        past_k, past_v = (keys_t, values) if every_row else (keys_t[rows], values[rows])
        if last_only:
            q, mask, t = q[:, -1:], mask[:, :, -1:], 1
        q = q.reshape(b, t, self.n_head, c // self.n_head).transpose(1, 2) * (1.0 / (shape[-1] ** 0.5))
        att = torch.baddbmm(mask.expand(b, self.n_head, t, -1).reshape(b * self.n_head, t, -1),
                            q.reshape(b * self.n_head, t, -1), past_k.reshape(b * self.n_head, shape[-1], -1))
        y = torch.bmm(att.softmax(dim=-1), past_v.reshape(b * self.n_head, -1, shape[-1]))
        return self.proj(y.view(b, self.n_head, t, -1).transpose(1, 2).reshape(b, t, c))


class HumanFlags(nn.Module):
    """A linear map of the human flags, without bias, that starts at zero and draws no random numbers.
    Registered after every other part of a model, it changes neither their initial weights nor their
    order in the optimiser; on data without human drivers it gets no gradient and stays zero, so such a
    model is the one without flags, and a model saved before them loads with zeros (`dt.train.load_weights`)."""

    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(n_out, n_in))

    def forward(self, flags: torch.Tensor) -> torch.Tensor:
        return F.linear(flags, self.weight)


class Block(nn.Module):
    """Pre-LayerNorm transformer block, as in GPT-2."""

    fused = False

    def __init__(self, n_embd: int, n_head: int, p_drop: float) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(n_embd), nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, p_drop)
        self.fc, self.out = nn.Linear(n_embd, 4 * n_embd), nn.Linear(4 * n_embd, n_embd)
        self.p_drop = p_drop

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), mask)
        return x + dropout(self.out(F.gelu(self.fc(self.ln2(x)))), self.p_drop, self.training, self.fused)

    def step(self, x: torch.Tensor, mask: torch.Tensor, keys_t: torch.Tensor, values: torch.Tensor,
             rows: torch.Tensor, pos: torch.Tensor, every_row: bool, last_only: bool) -> torch.Tensor:
        """The new tokens through the block with the cached past (see SelfAttention.step); with
        `last_only` (the last block) only the newest token's output, the one the head reads."""
        y = self.attn.step(self.ln1(x), mask, keys_t, values, rows, pos, every_row, last_only)
        x = (x[:, -1:] if last_only else x) + y
        return x + self.out(F.gelu(self.fc(self.ln2(x))))


class DecisionTransformer(nn.Module):
    fused = False

    def __init__(self, cfg: DTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.n_embd
        self.embed_return = nn.Linear(1, d)
        self.embed_action = nn.Linear(cfg.n_slots, d)
        self.embed_timestep = nn.Embedding(cfg.max_ep_len, d)
        self.embed_ln = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(Block(d, cfg.n_head, cfg.dropout) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        if cfg.state_encoder == "vehicles":
            dv = cfg.vehicle_embd
            self.embed_vehicle = nn.Linear(FEATURES_PER_SLOT, dv)
            self.vehicle_blocks = nn.ModuleList(Block(dv, cfg.vehicle_heads, cfg.dropout)
                                                for _ in range(cfg.vehicle_layers))
            self.ln_vehicle = nn.LayerNorm(dv)
            self.embed_state = nn.Linear(dv, d)
            self.predict_action = nn.Sequential(nn.Linear(d + dv, d), nn.GELU(), nn.Linear(d, cfg.action_horizon))
        else:
            self.embed_state = nn.Linear(cfg.state_dim, d)
            self.predict_action = nn.Linear(d, cfg.action_horizon * cfg.n_slots)
        self.apply(self._init_weights)
        self.human = HumanFlags(1, cfg.vehicle_embd) if cfg.state_encoder == "vehicles" else HumanFlags(cfg.n_slots, d)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def _time(self, timesteps: torch.Tensor) -> torch.Tensor:
        return self.embed_timestep(timesteps.clamp(0, self.cfg.max_ep_len - 1))

    def _encode_states(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(..., input_dim) -> state token embeddings (..., C) and, with the vehicle encoder,
        every slot's encoding (..., n_slots, vehicle_embd)."""
        features, humans = split_humans(states, self.cfg.n_slots)
        if self.cfg.state_encoder == "flat":
            return self.embed_state(features) + self.human(humans), None
        lead, n = states.shape[:-1], self.cfg.n_slots
        v = (self.embed_vehicle(features.reshape(-1, n, FEATURES_PER_SLOT))
             + self.human(humans.reshape(-1, n, 1)))  # (N, n_slots, dv)
        every = torch.ones(n, n, dtype=torch.bool, device=states.device)  # slots attend to each other
        for block in self.vehicle_blocks:
            v = block(v, every)
        v = self.ln_vehicle(v).reshape(*lead, n, -1)
        return self.embed_state(v.mean(dim=-2)), v

    def _head(self, x: torch.Tensor, vehicles: torch.Tensor | None, chunk: bool) -> torch.Tensor:
        """Accelerations from state token outputs (..., C) and slot encodings: the chunk
        (..., action_horizon, n_slots), or its first step (..., n_slots)."""
        h = self.ln_f(x)
        if vehicles is None:
            out = self.predict_action(h).unflatten(-1, (self.cfg.action_horizon, self.cfg.n_slots))
        else:
            h = h.unsqueeze(-2).expand(*vehicles.shape[:-1], h.shape[-1])
            out = self.predict_action(torch.cat([h, vehicles], dim=-1)).transpose(-1, -2)
        return torch.tanh(out if chunk else out[..., 0, :]) * self.cfg.accel_limit_mps2

    def forward(self, returns: torch.Tensor, states: torch.Tensor, actions: torch.Tensor,
                timesteps: torch.Tensor, chunk: bool = False) -> torch.Tensor:
        """returns (B, L, 1), states (B, L, input_dim), actions (B, L, n_slots), timesteps (B, L) ->
        predicted actions (B, L, n_slots): entry t is read from the token of state t, so it sees
        returns and states of steps t-K+1 .. t and actions of steps t-K+1 .. t-1. With `chunk`, every
        entry is the predicted chunk of steps t .. t+H-1: (B, L, action_horizon, n_slots)."""
        b, n = states.shape[:2]
        if not self.cfg.past_actions:
            actions = torch.zeros_like(actions)
        time_emb = self._time(timesteps)  # (B, L, C)
        state_emb, vehicles = self._encode_states(states)
        tokens = torch.stack([self.embed_return(returns) + time_emb, state_emb + time_emb,
                              self.embed_action(actions) + time_emb], dim=2)  # (B, L, 3, C)
        x = dropout(self.embed_ln(tokens.reshape(b, 3 * n, -1)), self.cfg.dropout, self.training, self.fused)
        mask = window_mask(n, self.cfg.context_k, x.device)
        for block in self.blocks:
            x = block(x, mask)
        return self._head(x.reshape(b, n, 3, -1)[:, :, 1], vehicles, chunk)

    def step(self, cache: KVCache, rows: torch.Tensor, returns: torch.Tensor, states: torch.Tensor,
             prev_actions: torch.Tensor, t: torch.Tensor, chunk: bool = False) -> torch.Tensor:
        """One rollout step for the episodes in cache rows `rows`: feed the previous action (a_{t-1},
        ignored where t == 0), the return-to-go R_t and the state s_t; returns the action a_t (b, n_slots),
        or with `chunk` the predicted chunk (b, action_horizon, n_slots).
        returns (b, 1), states (b, input_dim), prev_actions (b, n_slots), t (b,) long."""
        x, vehicles, mask, pos, every_row = self.step_tokens(cache, rows, returns, states, prev_actions, t)
        last = len(self.blocks) - 1
        for i, (block, keys_t, values) in enumerate(zip(self.blocks, cache.keys, cache.values)):
            x = block.step(x, mask, keys_t, values, rows, pos, every_row, last_only=i == last)
        return self._head(x[:, -1], vehicles, chunk)

    def step_tokens(self, cache: KVCache, rows: torch.Tensor, returns: torch.Tensor, states: torch.Tensor,
                    prev_actions: torch.Tensor, t: torch.Tensor) -> tuple:
        """A step's three new tokens (b, 3, C) and slot encodings, their places `pos` (b, 3) in the ring
        (recorded in `cache.index`), the additive attention mask (b, 1, 3, M) over the ring, and whether
        `rows` is every cache row in order."""
        if not self.cfg.past_actions:
            prev_actions = torch.zeros_like(prev_actions)
        state_emb, vehicles = self._encode_states(states)
        x = self.embed_ln(torch.stack([self.embed_action(prev_actions) + self._time((t - 1).clamp(min=0)),
                                       self.embed_return(returns) + self._time(t),
                                       state_emb + self._time(t)], dim=1))  # (b, 3, C)
        q_idx = 3 * t[:, None] + torch.arange(-1, 2, device=x.device)  # (b, 3) token indices a_{t-1}, R_t, s_t
        pos = torch.remainder(q_idx, cache.size)  # their places in the ring
        cache.index[rows[:, None], pos] = torch.where(q_idx >= 0, q_idx, torch.full_like(q_idx, NO_STEP))
        key_idx = cache.index[rows]  # (b, M)
        allowed = ((key_idx[:, None, :] <= q_idx[:, :, None]) & (key_idx[:, None, :] >= 0)
                   & (torch.div(key_idx[:, None, :], 3, rounding_mode="floor")
                      > torch.div(q_idx[:, :, None], 3, rounding_mode="floor") - self.cfg.context_k))
        allowed |= torch.arange(cache.size, device=x.device) == pos[:, :, None]  # an empty a_{-1} sees itself
        # additive (b, 1, 3, M): made once for every layer, not converted from booleans in each
        mask = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill_(~allowed, float("-inf"))[:, None]
        every_row = rows.numel() == cache.rows and bool((rows == torch.arange(cache.rows)).all())
        return x, vehicles, mask, pos, every_row

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def new_cache(self, rows: int) -> KVCache:
        return KVCache(self.cfg, rows)


class KVCache:
    """Keys and values of every episode slot's recent tokens, per layer, in a ring of 3K + 2 places: the
    tokens of steps t-K .. t that the newest step's three tokens attend to (K: context_k)."""

    def __init__(self, cfg: DTConfig, slots: int, device: torch.device | str = "cpu") -> None:
        self.size, self.rows = 3 * cfg.context_k + 2, slots
        hs = cfg.n_embd // cfg.n_head
        self.keys = [torch.zeros(slots, cfg.n_head, hs, self.size, device=device) for _ in range(cfg.n_layer)]
        """Per layer, keys transposed (slots, nh, hs, places): the layout the attention reads fastest."""
        self.values = [torch.zeros(slots, cfg.n_head, self.size, hs, device=device) for _ in range(cfg.n_layer)]
        self.index = torch.full((slots, self.size), NO_STEP, dtype=torch.long, device=device)
        """Token index (3 t + 0/1/2 for R_t, s_t, a_t) held in each place; NO_STEP where empty."""

    def clear(self, row: int) -> None:
        self.index[row] = NO_STEP

    def take(self, old: KVCache) -> None:
        """Copy the rows of a smaller cache (the policy grows its cache as episodes are added)."""
        n = old.rows
        self.index[:n] = old.index
        for new_layer, old_layer in zip(self.keys + self.values, old.keys + old.values):
            new_layer[:n] = old_layer


class BehaviourCloning(nn.Module):
    def __init__(self, cfg: BCConfig) -> None:
        super().__init__()
        self.cfg = cfg
        width = [cfg.history_steps * cfg.state_dim] + [cfg.hidden] * cfg.layers
        layers: list[nn.Module] = []
        for a, b in zip(width[:-1], width[1:]):
            layers += [nn.Linear(a, b), nn.GELU(), nn.Dropout(cfg.dropout)]
        self.net = nn.Sequential(*layers, nn.Linear(width[-1], cfg.n_slots))
        self.human = HumanFlags(cfg.history_steps * cfg.n_slots, width[1])
        """The human flags' share of the first layer."""

    def _act(self, features: torch.Tensor, humans: torch.Tensor) -> torch.Tensor:
        """Histories (..., history_steps, state_dim) and their flags (..., history_steps, n_slots) ->
        accelerations (..., n_slots)."""
        first = self.net[0](features.flatten(-2)) + self.human(humans.flatten(-2))
        return torch.tanh(self.net[1:](first)) * self.cfg.accel_limit_mps2

    def forward(self, returns: torch.Tensor, states: torch.Tensor, actions: torch.Tensor,
                timesteps: torch.Tensor, chunk: bool = False) -> torch.Tensor:
        """As `DecisionTransformer.forward`; entry t sees the states of steps t-H+1 .. t of the window
        (zeros before it) and nothing else."""
        h = self.cfg.history_steps
        # windows (B, L, h, .) of the features and of the flags, each padded (B, L + h - 1, .) first
        out = self._act(*(F.pad(z, (0, 0, h - 1, 0)).unfold(1, h, 1).transpose(-1, -2)
                          for z in split_humans(states, self.cfg.n_slots)))  # (B, L, n_slots)
        return out.unsqueeze(-2) if chunk else out

    def step(self, cache: StateCache, rows: torch.Tensor, returns: torch.Tensor, states: torch.Tensor,
             prev_actions: torch.Tensor, t: torch.Tensor, chunk: bool = False) -> torch.Tensor:
        """One rollout step: the new states join their rows' histories, the oldest drops out."""
        cache.states[rows] = torch.cat([cache.states[rows, 1:], states[:, None]], dim=1)
        out = self._act(*split_humans(cache.states[rows], self.cfg.n_slots))
        return out.unsqueeze(-2) if chunk else out

    def new_cache(self, rows: int) -> StateCache:
        return StateCache(self.cfg, rows)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


class StateCache:
    """Each episode slot's last `history_steps` normalised states (zeros before its first step)."""

    def __init__(self, cfg: BCConfig, slots: int) -> None:
        self.rows = slots
        self.states = torch.zeros(slots, cfg.history_steps, cfg.input_dim)

    def clear(self, row: int) -> None:
        self.states[row] = 0.0

    def take(self, old: StateCache) -> None:
        self.states[:old.rows] = old.states


MODEL_KINDS = {DT_KIND: (DTConfig, DecisionTransformer), BC_KIND: (BCConfig, BehaviourCloning)}
"""A saved model's `kind` -> its config and model classes."""


def kind_of(cfg: DTConfig | BCConfig) -> str:
    return next(kind for kind, (c, _) in MODEL_KINDS.items() if isinstance(cfg, c))


def build_model(cfg: DTConfig | BCConfig) -> nn.Module:
    return MODEL_KINDS[kind_of(cfg)][1](cfg)


def state_features(states: torch.Tensor, status: torch.Tensor, route_pos_m: torch.Tensor) -> torch.Tensor:
    """(..., n_slots, 6) states, (..., n_slots) status and route positions -> (..., n_slots * 10) model
    input, before normalisation: per slot the 6 values, the route position, then a one-hot status.
    A waiting slot holds its entry point at speed 0 and route position 0, a slot that has left its
    route's end point at speed 0 and the route's length; the one-hot tells them apart."""
    status = torch.as_tensor(status, dtype=torch.long)
    onehot = F.one_hot(status.clamp(0, 2), 3).to(torch.float32)
    pos = torch.as_tensor(route_pos_m, dtype=torch.float32).unsqueeze(-1)
    x = torch.cat([torch.as_tensor(states, dtype=torch.float32), pos, onehot], dim=-1)
    return x.flatten(-2)


def with_humans(states: torch.Tensor, humans: torch.Tensor) -> torch.Tensor:
    """Normalised features (..., state_dim) and per-slot human flags (..., n_slots) -> the model's state
    input (..., input_dim); the flags are 0 or 1, not normalised."""
    return torch.cat([states, torch.as_tensor(humans, device=states.device).to(states.dtype)], dim=-1)


def split_humans(states: torch.Tensor, n_slots: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of `with_humans`."""
    return states[..., :-n_slots], states[..., -n_slots:]
