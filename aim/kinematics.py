"""One vehicle's futures under the suite's dynamics: positions and speeds at the next steps when it
brakes or accelerates at a bound, with velocity noise at its bound or as a spread. The simulator's
update, position += next speed x dt, throughout. Pure numpy; shared by the safety filter and the
bounds on human drivers.
"""
from __future__ import annotations

import math

import numpy as np


def next_speed(v: float, a: float, dt: float, v_max: float, u: float) -> float:
    """The environment's executed speed: (v + a dt)(1 + u), clipped to [0, v_max]."""
    w = (v + a * dt) * (1.0 + u)
    return v_max if w > v_max else (0.0 if w < 0.0 else w)


def stop_distance_m(v: float, b: float, dt: float, scale: float) -> float:
    """Distance covered braking at b from speed v, every executed speed times `scale`."""
    m = int(v / (b * dt) + 1e-9)
    return scale * dt * (m * v - b * dt * m * (m + 1) / 2) if m > 0 else 0.0


def brake_spread_m(v: float, b: float, dt: float, u: float) -> float:
    """Standard deviation of where braking at b from v stops under noise uniform in [-u, u] on every
    step (each step's deviation of the executed speed carries on to every later step): about
    dt u b dt sqrt(sum_i i^4 / 3) over the m braking steps (2.8 m from 10 m/s at u = 0.02, as a
    simulation of the draws gives)."""
    m = int(v / (b * dt) + 1e-9)
    if u <= 0 or m <= 0:
        return 0.0
    return dt * u * b * dt * math.sqrt(m * (m + 1) * (2 * m + 1) * (3 * m * m + 3 * m - 1) / 90.0)


def go_spread_m(speeds_mps: np.ndarray, dt: float, u: float) -> np.ndarray:
    """Standard deviation of the position after each step of a saturated plan moving on at nominal
    `speeds_mps` under noise uniform in [-u, u] on every step: sqrt(u^2/3 sum_j v_j^2 (k - j + 1)^2) dt."""
    j = np.arange(1, len(speeds_mps) + 1, dtype=float)
    w = np.asarray(speeds_mps, dtype=float) ** 2
    s0, s1, s2 = w.cumsum(), np.cumsum(j * w), np.cumsum(j * j * w)
    k1 = j + 1.0
    return dt * u / math.sqrt(3.0) * np.sqrt(np.maximum(k1 * k1 * s0 - 2 * k1 * s1 + s2, 0.0))


def brake_positions(s: float, v: float, b: float, dt: float, scale: float) -> np.ndarray:
    """Positions after 1, 2, ... steps of braking at b until stopped (at least one entry)."""
    k = np.arange(1, max(1, int(math.ceil(v / (b * dt) - 1e-9))) + 1)
    return s + dt * np.cumsum(np.maximum(v - k * b * dt, 0.0) * scale)


def go_speeds(v: float, a: float, dt: float, v_max: float, u: float, n: int) -> np.ndarray:
    """Executed speeds after 1..n steps of accelerating at a, noise u on every step compounding
    (v' = (v + a dt)(1 + u), clipped to v_max): the exact bound for u > 0, since the map is monotone."""
    k = np.arange(1, n + 1)
    if abs(u) < 1e-12:
        return np.minimum(v + k * a * dt, v_max)
    r = 1.0 + u
    fixed = -r * a * dt / (r - 1.0)
    return np.minimum(fixed + r ** k * (v - fixed), v_max)


def go_positions(s: float, v: float, a: float, dt: float, v_max: float, u: float, end_m: float,
                 compound: bool) -> np.ndarray:
    """Positions after 1, 2, ... steps of accelerating at a up to v_max, until beyond `end_m`; the noise
    compounds (`compound`, the fast edge) or scales each step's nominal speed by 1 + u."""
    slowest = max(min(v + a * dt, v_max) * (1.0 - abs(u)) ** 2, 1e-3)
    n = int(max(end_m - s, 0.0) / (slowest * dt)) + 2
    n = min(n, int(max(v_max - v, 0.0) / (a * dt)) + 4 + int(max(end_m - s, 0.0) / (v_max * (1.0 - abs(u)) * dt)))
    w = go_speeds(v, a, dt, v_max, u, n) if compound else np.minimum(go_speeds(v, a, dt, v_max, 0.0, n) * (1.0 + u), v_max)
    p = s + dt * w.cumsum()
    last = int(p.searchsorted(end_m, side="left"))
    return p[:last + 1]


def slow_edge(s: float, v: float, a: float, dt: float, v_max: float, u: float, clear_m: float,
              end_m: float, pause_steps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A committed vehicle's least progress: from (s, v) accelerating at a (executed speeds times 1 - u)
    until it has cleared the box's tiles at `clear_m`, then, after standing for `pause_steps`, holding
    that speed to `end_m`. Positions from now (the first is s) and bounds on the nominal speeds they
    move on at."""
    n = int(math.ceil(max(v_max - v, 0.0) / (a * dt))) + int(max(clear_m - s, 0.0) / max(v * dt, 1e-3) + 1) + 2
    n = min(n, int(math.sqrt(2 * max(clear_m - s, 0.0) / a) / dt) + 3) if v < a * dt else n
    k = np.arange(1, n + 1)
    w = np.minimum(v + k * a * dt, v_max)
    p = s + dt * np.cumsum(w * (1.0 - u))
    c = min(int(p.searchsorted(clear_m, side="left")), n - 1)
    held = w[c]
    rest = int(max(end_m - p[c], 0.0) / (held * (1.0 - u) * dt)) + 2
    tail = p[c] + dt * held * (1.0 - u) * np.arange(1, rest + 1)
    pos = np.concatenate(([s], p[:c + 1], np.full(pause_steps, p[c]), tail))
    speed = np.concatenate(([v], w[:c + 1], np.full(pause_steps + rest, held)))
    last = int(pos.searchsorted(end_m, side="left"))
    return pos[:last + 1], speed[:last + 1]


def padded(arr: np.ndarray, n: int) -> np.ndarray:
    """`arr` continued to length n with its last value (a vehicle that has stopped stays there)."""
    return np.concatenate([arr, np.full(n - len(arr), arr[-1])]) if len(arr) < n else arr
