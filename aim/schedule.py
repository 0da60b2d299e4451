"""The optimal-schedule reference: every vehicle's box-entry time, chosen to minimise the total delay.

The model. Each vehicle crosses in one of two ways:

- `fast`: it reaches the entry line at time T with the speed it would have had in free flow (u) and
  from there drives as in free flow (full acceleration up to v_max). Before the line it gets there
  late by changing to a speed w, holding it, and accelerating back to u: T runs from its free-flow
  time E up to the latest time such a profile allows (w as low as the approach length permits).
- `stop`: it stops at the stop line (braking at the limit as late as possible), waits, and leaves
  the line from rest at time T, no earlier than it can have stopped there.

For a pair of vehicles whose routes' footprints meet (computed once per network on a grid of fine
tiles, without the static buffer AIM uses), the later one may enter the shared stretch only once
the earlier one has left it, plus a time buffer. Vehicles from the same arm keep their order and a
following headway; vehicles bound for the same exit keep their distance along it. For a fixed order
and fixed modes, giving every vehicle its earliest allowed time is optimal (all constraints are of
the form T_later >= T_earlier + separation), so `solve_enumerate` tries every order consistent with
first-in-first-out on each arm and every mode vector; `solve_milp` states the same problem as a
mixed-integer program with disjunctive pair constraints and hands it to HiGHS.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from aim.tiles import grid_for_routes, route_coverage
from sumo_bridge.errors import ConfigError
from sumo_bridge.routes import RoutePath

MODES = ("fast", "stop")
NEVER = -1.0e4
"""Time offset standing for 'before the start' (a stopped vehicle already occupies that stretch) [s]."""


@dataclass(frozen=True)
class ScheduleConfig:
    """The optimal schedule's parameters: buffers as small as the execution allows."""

    tile_m: float = 0.25
    """Resolution of the footprint-overlap computation [m]."""
    time_buffer_s: float = 0.1
    """Least time between one vehicle leaving a shared stretch and the next entering it [s]."""
    follow_gap_m: float = 1.0
    """Least bumper-to-bumper gap between vehicles on the same lane [m]."""
    stop_margin_m: float = 0.5
    """A stopping vehicle stops this far before the entry line [m]."""
    solver: str = "auto"
    """'enumerate', 'milp', or 'auto' (enumerate up to `enumerate_max_vehicles`, else MILP)."""
    enumerate_max_vehicles: int = 6

    def __post_init__(self) -> None:
        if self.solver not in ("auto", "enumerate", "milp"):
            raise ConfigError(f"schedule.solver must be auto, enumerate or milp, got '{self.solver}'")
        if self.tile_m <= 0 or self.time_buffer_s < 0 or self.follow_gap_m < 0 or self.stop_margin_m < 0:
            raise ConfigError("schedule: tile_m must be > 0 and the buffers >= 0")


@dataclass(frozen=True)
class Kinematics:
    dt_s: float
    v_max_mps: float
    accel_mps2: float
    length_m: float
    width_m: float


# ---- one vehicle's profiles ----------------------------------------------------------------------
def accel_time_s(v0: float, dist_m: float, a: float, vmax: float) -> float:
    """Time to cover `dist_m` from speed v0 accelerating at a up to vmax, then cruising."""
    d_acc = max(0.0, (vmax * vmax - v0 * v0) / (2 * a))
    if dist_m <= d_acc:
        return (math.sqrt(v0 * v0 + 2 * a * dist_m) - v0) / a
    return (vmax - v0) / a + (dist_m - d_acc) / vmax


def accel_times_s(v0: np.ndarray, dist_m: np.ndarray, a: float, vmax: float) -> np.ndarray:
    """`accel_time_s` of many (v0, dist_m) at once, the same operations in the same order (so the same
    numbers); dist_m >= 0."""
    d_acc = np.maximum(0.0, (vmax * vmax - v0 * v0) / (2 * a))
    ramp = (np.sqrt(v0 * v0 + 2 * a * dist_m) - v0) / a
    return np.where(dist_m <= d_acc, ramp, (vmax - v0) / a + (dist_m - d_acc) / vmax)


@dataclass(frozen=True)
class VehicleModel:
    """What the schedule needs of one vehicle: time bounds per mode and time offsets along its route."""

    route: RoutePath
    entry_time_s: float
    entry_pos_m: float
    entry_speed_mps: float
    u_mps: float
    """Free-flow speed at the entry line [m/s]."""
    earliest_s: dict[str, float]
    latest_s: dict[str, float]
    stop_line_m: float

    def offset_s(self, mode: str, s_m: float, k: Kinematics) -> float:
        """Time from T (entry line for `fast`, leaving the stop line for `stop`) until the front is at s."""
        entry = self.route.box_entry_m
        if mode == "fast":
            if s_m >= entry:
                return accel_time_s(self.u_mps, s_m - entry, k.accel_mps2, k.v_max_mps)
            # Before the line the vehicle is in its final acceleration up to u: earlier than at speed u.
            v_sq = self.u_mps ** 2 - 2 * k.accel_mps2 * (entry - s_m)
            return -(self.u_mps - math.sqrt(max(v_sq, 0.0))) / k.accel_mps2
        if s_m < self.stop_line_m:
            return NEVER
        return accel_time_s(0.0, s_m - self.stop_line_m, k.accel_mps2, k.v_max_mps)

    def exit_offset_s(self, mode: str, k: Kinematics) -> float:
        return self.offset_s(mode, self.route.length_m, k)


def fast_profile_time(v0: float, w: float, u: float, dist_m: float, a: float) -> float | None:
    """Time to the entry line changing speed from v0 to w, holding w, accelerating at a to u; None if the
    distance is too short for it."""
    d_change = abs(v0 * v0 - w * w) / (2 * a)
    d_final = (u * u - w * w) / (2 * a)
    hold = dist_m - d_change - d_final
    if hold < -1e-9 or w <= 0:
        return None
    return abs(v0 - w) / a + max(hold, 0.0) / w + (u - w) / a


def lowest_hold_speed(v0: float, u: float, dist_m: float, a: float) -> float:
    """The least w for which the fast profile fits in `dist_m`."""
    lo, hi = 1e-3, u
    if fast_profile_time(v0, lo, u, dist_m, a) is not None:
        return lo
    for _ in range(60):
        mid = (lo + hi) / 2
        if fast_profile_time(v0, mid, u, dist_m, a) is None:
            lo = mid
        else:
            hi = mid
    return hi


def vehicle_model(route: RoutePath, entry_time_s: float, entry_pos_m: float, entry_speed_mps: float,
                  k: Kinematics, stop_margin_m: float) -> VehicleModel:
    a, vmax = k.accel_mps2, k.v_max_mps
    dist = route.box_entry_m - entry_pos_m
    u = min(vmax, math.sqrt(entry_speed_mps ** 2 + 2 * a * dist))
    earliest_fast = entry_time_s + accel_time_s(entry_speed_mps, dist, a, vmax)
    w_min = lowest_hold_speed(entry_speed_mps, u, dist, a)
    latest_fast = entry_time_s + (fast_profile_time(entry_speed_mps, w_min, u, dist, a) or 0.0)
    stop_line = route.box_entry_m - stop_margin_m
    d_stop = stop_line - entry_pos_m
    brake = entry_speed_mps ** 2 / (2 * a)
    if d_stop >= brake and entry_speed_mps > 0:
        earliest_stop = entry_time_s + (d_stop - brake) / entry_speed_mps + entry_speed_mps / a
    else:
        earliest_stop = math.inf
    return VehicleModel(route, entry_time_s, entry_pos_m, entry_speed_mps, u,
                        {"fast": earliest_fast, "stop": earliest_stop},
                        {"fast": max(latest_fast, earliest_fast), "stop": math.inf}, stop_line)


# ---- pairs ------------------------------------------------------------------------------------------
def conflict_stretches(routes: list[RoutePath], k: Kinematics, tile_m: float) -> dict[tuple[str, str], tuple]:
    """For each ordered pair of routes whose footprints meet: the stretch (s_in, s_out) of the first
    route's front positions during which its footprint touches tiles the second route touches."""
    grid = grid_for_routes(routes, tile_m, k.width_m)
    cover = {r.route_id: route_coverage(r, grid, k.length_m, k.width_m, 0.0, sample_m=min(0.05, tile_m / 2))
             for r in routes}
    out = {}
    for r in routes:
        for q in routes:
            if r.route_id == q.route_id:
                continue
            cr, cq = cover[r.route_id], cover[q.route_id]
            shared = np.isin(cr.tiles, cq.tiles)
            if shared.any():
                out[(r.route_id, q.route_id)] = (float(cr.s_in_m[shared].min()), float(cr.s_out_m[shared].max()))
    return out


@dataclass(frozen=True)
class Problem:
    """Separations sep[(i, j)][(mi, mj)]: if i goes before j in modes mi, mj then T_j - T_i >= sep."""

    vehicles: tuple[VehicleModel, ...]
    sep: dict[tuple[int, int], dict[tuple[str, str], float]]
    fixed_order: frozenset[tuple[int, int]]
    """Pairs (i, j) where i must go first (same arm, i entered first)."""
    exit_offset_s: tuple[dict[str, float], ...]
    free_exit_s: tuple[float, ...]


def build_problem(vehicles: list[VehicleModel], stretches: dict, k: Kinematics, cfg: ScheduleConfig) -> Problem:
    n = len(vehicles)
    sep: dict[tuple[int, int], dict[tuple[str, str], float]] = {}
    fixed = set()
    spacing = k.length_m + cfg.follow_gap_m
    for i, j in itertools.permutations(range(n), 2):
        vi, vj = vehicles[i], vehicles[j]
        ri, rj = vi.route, vj.route
        same_origin, same_dest = ri.origin == rj.origin, ri.destination == rj.destination
        key = (ri.route_id, rj.route_id)
        if key not in stretches and not same_origin and not same_dest:
            continue
        if same_origin and (vj.entry_time_s, j) < (vi.entry_time_s, i):
            continue  # j entered first on this arm: j always goes first
        if same_origin:
            fixed.add((i, j))
        table = {}
        for mi, mj in itertools.product(MODES, MODES):
            need = -math.inf
            if key in stretches:
                _, b_i = stretches[key]
                a_j, _ = stretches[(rj.route_id, ri.route_id)]
                need = vi.offset_s(mi, b_i, k) - vj.offset_s(mj, a_j, k) + cfg.time_buffer_s
            if same_origin:  # the follower's front stays a vehicle length plus gap behind the leader's
                x = ri.box_entry_m
                need = max(need, vi.offset_s(mi, x + spacing, k) - vj.offset_s(mj, x, k))
            if same_dest:
                xs_i = ri.box_exit_m + np.linspace(0.0, ri.length_m - ri.box_exit_m - spacing, 40)
                xs_j = rj.box_exit_m + (xs_i - ri.box_exit_m)
                need = max(need, max(vi.offset_s(mi, xi + spacing, k) - vj.offset_s(mj, xj, k)
                                     for xi, xj in zip(xs_i, xs_j)))
            table[(mi, mj)] = need
        sep[(i, j)] = table
    exits = tuple({m: v.exit_offset_s(m, k) for m in MODES} for v in vehicles)
    free = tuple(v.earliest_s["fast"] + exits[i]["fast"] for i, v in enumerate(vehicles))
    return Problem(tuple(vehicles), sep, frozenset(fixed), exits, free)


@dataclass(frozen=True)
class Schedule:
    times_s: tuple[float, ...]
    """T of each vehicle: entry-line time (fast) or time it leaves the stop line (stop) [s]."""
    modes: tuple[str, ...]
    total_delay_s: float
    solver: str
    solve_time_s: float


def _delay(p: Problem, times, modes) -> float:
    return float(sum(t + p.exit_offset_s[i][m] - p.free_exit_s[i] for i, (t, m) in enumerate(zip(times, modes))))


def solve_enumerate(p: Problem) -> Schedule:
    """Every FIFO-consistent order and mode vector, each vehicle at its earliest allowed time."""
    start = time.perf_counter()
    n = len(p.vehicles)
    best: tuple[float, tuple, tuple] | None = None
    orders = [o for o in itertools.permutations(range(n))
              if all(o.index(i) < o.index(j) for i, j in p.fixed_order)]
    for modes in itertools.product(MODES, repeat=n):
        if any(math.isinf(p.vehicles[i].earliest_s[m]) for i, m in enumerate(modes)):
            continue
        for order in orders:
            times = [0.0] * n
            ok = True
            for pos, j in enumerate(order):
                t = p.vehicles[j].earliest_s[modes[j]]
                for i in order[:pos]:
                    s = p.sep.get((i, j))
                    if s is not None:
                        need = s[(modes[i], modes[j])]
                        if not _feasible_sep(need):
                            ok = False
                            break
                        t = max(t, times[i] + need)
                if not ok:
                    break
                if t > p.vehicles[j].latest_s[modes[j]] + 1e-9:
                    ok = False
                    break
                times[j] = t
            if ok:
                d = _delay(p, times, modes)
                if best is None or d < best[0] - 1e-9:
                    best = (d, tuple(times), modes)
    if best is None:
        raise ValueError("no feasible schedule")
    return Schedule(best[1], best[2], best[0], "enumerate", time.perf_counter() - start)


def _feasible_sep(s: float) -> bool:
    """A separation this large stands for a combination that cannot happen (see NEVER)."""
    return s < -NEVER / 10


def solve_milp(p: Problem, time_limit_s: float = 60.0) -> Schedule:
    """The same problem as a MILP: T_i continuous, z_i = 1 for `stop`, y_ab = 1 if a goes before b."""
    start = time.perf_counter()
    n = len(p.vehicles)
    pairs = sorted({(min(i, j), max(i, j)) for i, j in p.sep})
    y_of = {pair: 2 * n + k for k, pair in enumerate(pairs)}
    n_var = 2 * n + len(pairs)
    horizon = max(v.entry_time_s for v in p.vehicles) + 60.0 * n + 100.0
    big = 4 * horizon
    rows: list[np.ndarray] = []
    lo: list[float] = []
    hi: list[float] = []

    def add(coeffs: dict[int, float], lower: float, upper: float = np.inf) -> None:
        r = np.zeros(n_var)
        for idx, c in coeffs.items():
            r[idx] += c
        rows.append(r)
        lo.append(lower)
        hi.append(upper)

    for i, v in enumerate(p.vehicles):
        ef, es = v.earliest_s["fast"], v.earliest_s["stop"]
        if math.isinf(es):
            add({n + i: 1.0}, 0.0, 0.0)  # stopping is impossible for this vehicle
            es = ef
        add({i: 1.0, n + i: ef - es}, ef)  # T_i >= earliest of its mode
        add({i: 1.0, n + i: -big}, -np.inf, v.latest_s["fast"])  # fast: T_i <= latest
    for (i, j), table in p.sep.items():
        a, b = min(i, j), max(i, j)
        y = y_of[(a, b)]
        i_first_when_y = (i, j) == (a, b)
        for (mi, mj), s in table.items():
            if math.isinf(s) and s < 0:
                continue
            # indicator terms: 0 when this order and these modes hold, >= 1 otherwise
            coeffs: dict[int, float] = {}
            const = 0.0
            if i_first_when_y:
                coeffs[y] = -1.0
                const += 1.0
            else:
                coeffs[y] = 1.0
            for idx, m in ((i, mi), (j, mj)):
                if m == "stop":
                    coeffs[n + idx] = coeffs.get(n + idx, 0.0) - 1.0
                    const += 1.0
                else:
                    coeffs[n + idx] = coeffs.get(n + idx, 0.0) + 1.0
            if not _feasible_sep(s):  # forbid: the indicators may not all be 0
                add(coeffs, 1.0 - const)
                continue
            # T_j - T_i + big * (indicators) >= s
            row = {j: 1.0, i: -1.0}
            for idx, c in coeffs.items():
                row[idx] = row.get(idx, 0.0) + big * c
            add(row, s - big * const)
    for (a, b), y in y_of.items():
        if (a, b) in p.fixed_order:
            add({y: 1.0}, 1.0, 1.0)
        elif (b, a) in p.fixed_order:
            add({y: 1.0}, 0.0, 0.0)
    cost = np.zeros(n_var)
    cost[:n] = 1.0
    cost[n:2 * n] = [p.exit_offset_s[i]["stop"] - p.exit_offset_s[i]["fast"] for i in range(n)]
    upper = np.r_[np.full(n, horizon), np.ones(n + len(pairs))]
    x = _highs(cost, np.array(rows), np.array(lo), np.array(hi), np.zeros(n_var), upper, first_integer=n,
               time_limit_s=time_limit_s)
    times = tuple(float(t) for t in x[:n])
    modes = tuple("stop" if z > 0.5 else "fast" for z in x[n:2 * n])
    return Schedule(times, modes, _delay(p, times, modes), "milp", time.perf_counter() - start)


def _new_highs(highspy):
    """A HiGHS instance, created with stdout closed: its first creation in a process prints a banner
    that would end up in the middle of the suite's tables."""
    import os
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            return highspy.Highs()
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _highs(cost: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray, lb: np.ndarray, ub: np.ndarray,
           first_integer: int, time_limit_s: float) -> np.ndarray:
    """Minimise cost @ x subject to lo <= a @ x <= hi, lb <= x <= ub, x[first_integer:] integer (HiGHS)."""
    import highspy

    h = _new_highs(highspy)
    h.setOptionValue("output_flag", False)
    h.setOptionValue("time_limit", float(time_limit_s))
    h.setOptionValue("mip_rel_gap", 1e-9)
    n = len(cost)
    h.addVars(n, lb, ub)
    h.changeColsCost(n, np.arange(n, dtype=np.int32), cost)
    idx = np.arange(first_integer, n, dtype=np.int32)
    h.changeColsIntegrality(len(idx), idx, np.full(len(idx), highspy.HighsVarType.kInteger))
    nz = a != 0
    starts = np.r_[0, np.cumsum(nz.sum(axis=1))[:-1]].astype(np.int32)
    cols = np.nonzero(nz)[1].astype(np.int32)
    h.addRows(a.shape[0], np.where(np.isinf(lo), -highspy.kHighsInf, lo), np.where(np.isinf(hi), highspy.kHighsInf, hi),
              int(nz.sum()), starts, cols, a[nz])
    h.run()
    if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        raise ValueError(f"the schedule MILP was not solved: {h.modelStatusToString(h.getModelStatus())}")
    return np.asarray(h.getSolution().col_value)


def solve(p: Problem, cfg: ScheduleConfig) -> Schedule:
    use_enum = cfg.solver == "enumerate" or (cfg.solver == "auto" and len(p.vehicles) <= cfg.enumerate_max_vehicles)
    return solve_enumerate(p) if use_enum else solve_milp(p)
