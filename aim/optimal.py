"""The optimal schedule as a controller: solve once per episode, then track each vehicle's planned
position step by step, so SUMO and the collision checks judge it like any other controller."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aim.schedule import (Kinematics, Schedule, ScheduleConfig, VehicleModel, build_problem, conflict_stretches,
                          fast_profile_time, lowest_hold_speed, solve, vehicle_model)
from sumo_bridge.errors import ConfigError
from sumo_bridge.types import DRIVING, EpisodeContext, Observation


@dataclass(frozen=True)
class Segment:
    """Constant acceleration from (t0, s0, v0) for `duration_s`; the last segment runs on forever."""

    t0_s: float
    s0_m: float
    v0_mps: float
    accel_mps2: float
    duration_s: float


def _chain(t0: float, s0: float, v0: float, parts: list[tuple[float, float]]) -> list[Segment]:
    """Segments from (accel, duration) pairs."""
    out, t, s, v = [], t0, s0, v0
    for a, d in parts:
        if d <= 0:
            continue
        out.append(Segment(t, s, v, a, d))
        s += v * d + a * d * d / 2
        v += a * d
        t += d
    out.append(Segment(t, s, v, 0.0, math.inf))
    return out


def position_plan(vm: VehicleModel, mode: str, when_s: float, k: Kinematics) -> list[Segment]:
    """Continuous position plan of one vehicle for its scheduled mode and time."""
    a, v0 = k.accel_mps2, vm.entry_speed_mps
    dist = vm.route.box_entry_m - vm.entry_pos_m
    if mode == "fast":
        target = when_s - vm.entry_time_s
        lo, hi = lowest_hold_speed(v0, vm.u_mps, dist, a), vm.u_mps
        for _ in range(80):  # later arrival <=> lower hold speed
            mid = (lo + hi) / 2
            t = fast_profile_time(v0, mid, vm.u_mps, dist, a)
            lo, hi = (mid, hi) if t is not None and t > target else (lo, mid)
        w = hi
        d_change = abs(v0 * v0 - w * w) / (2 * a)
        d_final = (vm.u_mps ** 2 - w * w) / (2 * a)
        hold = max(0.0, dist - d_change - d_final)
        parts = [(a if w > v0 else -a, abs(v0 - w) / a), (0.0, hold / w), (a, (vm.u_mps - w) / a),
                 (a, max(0.0, (k.v_max_mps - vm.u_mps) / a))]
        return _chain(vm.entry_time_s, vm.entry_pos_m, v0, parts)
    d_stop = vm.stop_line_m - vm.entry_pos_m
    brake = v0 * v0 / (2 * a)
    cruise = (d_stop - brake) / v0
    stopped_at = vm.entry_time_s + cruise + v0 / a
    parts = [(0.0, cruise), (-a, v0 / a), (0.0, max(0.0, when_s - stopped_at)), (a, k.v_max_mps / a)]
    return _chain(vm.entry_time_s, vm.entry_pos_m, v0, parts)


def plan_position(segments: list[Segment], t_s: float) -> float:
    """Planned front position at time t [m]; before the first segment, its start."""
    seg = next(s for s in segments if t_s < s.t0_s + s.duration_s)  # the last one never ends
    dt = max(0.0, t_s - seg.t0_s)
    return seg.s0_m + seg.v0_mps * dt + seg.accel_mps2 * dt * dt / 2


class OptimalController:
    """Solves the schedule at the start of each episode and follows it."""

    name = "optimal"
    drives = True
    max_vehicles = 8
    """Its schedule is solved for a known, small set of vehicles: none in continuous flow."""
    continuous = False
    junction_type = "priority"
    reference = True
    human_drivers = False
    """Its schedule commands every vehicle: a human driver would not keep to it."""

    def __init__(self, cfg: ScheduleConfig = ScheduleConfig()) -> None:
        self.cfg = cfg
        self._stretches: dict[tuple, dict] = {}
        self.schedule: Schedule | None = None

    def reset(self, context: EpisodeContext) -> None:
        if context.scenario.has_humans:
            raise ConfigError(f"controller '{self.name}' schedules every vehicle: it cannot run with human drivers")
        self.ctx = context
        k = Kinematics(context.dt_s, context.v_max_mps, context.accel_limit_mps2, context.vehicle_length_m,
                       context.vehicle_width_m)
        key = (context.scenario.network, k, tuple(r.route_id for r in context.network_routes))
        if key not in self._stretches:
            self._stretches[key] = conflict_stretches(list(context.network_routes), k, self.cfg.tile_m)
        models = [vehicle_model(r, v.entry_time_s, context.entry_pos_m, v.entry_speed_mps, k, self.cfg.stop_margin_m)
                  for r, v in zip(context.routes, context.scenario.vehicles)]
        problem = build_problem(models, self._stretches[key], k, self.cfg)
        self.schedule = solve(problem, self.cfg)
        self.plans = [position_plan(m, mode, t, k)
                      for m, mode, t in zip(models, self.schedule.modes, self.schedule.times_s)]

    def act(self, obs: Observation) -> np.ndarray:
        """Speed that puts the front where the plan has it at the next step, within the limits."""
        dt, lim = self.ctx.dt_s, self.ctx.accel_limit_mps2
        accel = [0.0] * len(self.plans)
        for i, st in enumerate(obs.status_codes):
            if st == DRIVING:
                target_v = (plan_position(self.plans[i], obs.time_s + dt) - obs.route_pos[i]) / dt
                a = (target_v - obs.speed[i]) / dt
                accel[i] = lim if a > lim else (-lim if a < -lim else a)
        return np.array(accel)
