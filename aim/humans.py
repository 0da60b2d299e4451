"""What a human driver can still do: bounds for the coordinators that must keep out of its way.

A human-driven vehicle takes no commands. Of its future a coordinator knows bounds: it accelerates at
most its type's accel up to v_max, brakes at most its emergency decel, and never passes the vehicle
ahead of it on its lane (SUMO's car following); at the junction it does not yield to commanded
vehicles (docs/design.md, "Mixed traffic"). From where it is, the earliest step at which its front can
reach a point of its route is then a lower bound that only grows as it drives, until the vehicle ahead
of it is released (a commanded one that commits to crossing). A commanded vehicle that is out of every
tile before the earliest step a human can be in it never meets one there. Pure numpy, no SUMO.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from aim.kinematics import brake_positions, go_positions, go_speeds, padded
from aim.tiles import RouteCoverage
from sumo_bridge.routes import RoutePath
from sumo_bridge.types import DRIVING, LEFT, EpisodeContext, Observation

NEVER = np.iinfo(np.int64).max // 4
"""The step of a place a driver cannot reach (behind a vehicle that will not go on)."""

Earliest = Callable[[int, np.ndarray], np.ndarray]
"""A coordinator's lower bound on the step at which its vehicle j's front reaches each position."""
Committed = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]
"""A coordinator's committed vehicle j's fastest and slowest positions from now (None: j holds nothing)."""
_TRACK_GRID_M = 0.1
"""Spacing of the positions at which `Humans.track` reads a human's earliest steps [m]: its fastest
positions are rounded up to it."""


def earliest_steps(s_m: float, v_mps: float, start_step: int, xs_m: np.ndarray, accel_mps2: float,
                   dt_s: float, v_max_mps: float) -> np.ndarray:
    """For each route position in `xs_m`, the earliest step at which a front at `s_m` with speed `v_mps`
    at `start_step` can be there, accelerating at `accel_mps2` up to v_max."""
    xs_m = np.asarray(xs_m, dtype=float)
    if not len(xs_m):
        return np.zeros(0, dtype=np.int64)
    track = np.concatenate(([s_m], go_positions(s_m, v_mps, accel_mps2, dt_s, v_max_mps, 0.0, float(xs_m.max()),
                                                compound=True)))
    return start_step + track.searchsorted(xs_m, side="left").astype(np.int64)


def behind_leader(own_steps: np.ndarray, xs_m: np.ndarray, box_entry_m: float, length_m: float,
                  leader_steps: Callable[[np.ndarray], np.ndarray], dt_s: float, v_max_mps: float) -> np.ndarray:
    """`own_steps` bounded by the vehicle ahead on the arm: before the box the front stays behind the
    leader's rear (`leader_steps(ys)`: the leader's earliest steps at positions ys); into the box no
    earlier than the leader's rear has entered it, and from there at no more than v_max."""
    xs_m = np.asarray(xs_m, dtype=float)
    out = own_steps.copy()
    before = xs_m < box_entry_m
    if before.any():
        out[before] = np.maximum(out[before], leader_steps(xs_m[before] + length_m))
    if (~before).any():
        enter = int(leader_steps(np.array([box_entry_m + length_m]))[0])
        travel = np.floor((xs_m[~before] - box_entry_m) / (v_max_mps * dt_s)).astype(np.int64)
        out[~before] = NEVER if enter >= NEVER else np.maximum(out[~before], enter + travel)
    return out


class Humans:
    """The human drivers of one episode, as seen at one step: who is ahead of whom on each arm, and per
    tile the first step each human may hold it (as a coordinator holds a plan's cells: from the step
    before its front can enter the stretch, widened by the tile's time buffer)."""

    def __init__(self, ctx: EpisodeContext, cover: list[RouteCoverage], buffer_steps: np.ndarray, n_tiles: int,
                 accel_mps2: float, decel_mps2: float) -> None:
        self.ctx, self.cover, self.buffer_steps, self.n_tiles = ctx, cover, buffer_steps, n_tiles
        self.accel_mps2, self.decel_mps2 = accel_mps2, decel_mps2
        self.flags = [v.human for v in ctx.scenario.vehicles]
        self.indices = [i for i, h in enumerate(self.flags) if h]
        self.entry_steps = [int(round(v.entry_time_s / ctx.dt_s)) for v in ctx.scenario.vehicles]

    def __bool__(self) -> bool:
        return bool(self.indices)

    def begin(self, obs: Observation, step: int) -> None:
        """A new step: what was worked out for the last one no longer holds."""
        self.obs, self.step, self._cache = obs, step, {}
        self._ahead: dict[int, list[int]] | None = None

    def changed(self) -> None:
        """A vehicle ahead of a human has been given a plan: its reach is worked out again."""
        self._cache = {}

    def ahead(self, i: int) -> list[int]:
        """The vehicles ahead of i on its arm, nearest first: those driving by route position, then those
        still to enter in their order."""
        if self._ahead is None:
            obs, routes, by_arm, self._ahead = self.obs, self.ctx.routes, {}, {}
            for j, st in enumerate(obs.status_codes):
                if st != LEFT:
                    by_arm.setdefault(routes[j].origin, []).append(j)
            for members in by_arm.values():
                members.sort(key=lambda j: (obs.status_codes[j] != DRIVING, -obs.route_pos[j], self.entry_steps[j], j))
                for k, j in enumerate(members):
                    self._ahead[j] = members[:k][::-1]
        return self._ahead.get(i, [])

    def live(self) -> list[int]:
        """The human drivers driving, or still to enter (none once entry has closed, `entry_closed`)."""
        status = self.obs.status_codes
        if self.ctx.entry_closed(self.obs.time_s):
            return [h for h in self.indices if status[h] == DRIVING]
        return [h for h in self.indices if status[h] != LEFT]

    def earliest(self, h: int, xs_m: np.ndarray, automated: Earliest) -> np.ndarray:
        """The earliest step at which human h's front can be at each of `xs_m`: at full acceleration from
        where it is (or enters), behind the vehicle ahead of it until it is in the box."""
        obs, ctx = self.obs, self.ctx
        if obs.status_codes[h] == DRIVING:
            s, v, start = obs.route_pos[h], obs.speed[h], self.step
        else:
            s, v = ctx.entry_pos_m, ctx.scenario.vehicles[h].entry_speed_mps
            start = max(self.entry_steps[h], self.step + 1)
        steps = earliest_steps(s, v, start, xs_m, self.accel_mps2, ctx.dt_s, ctx.v_max_mps)
        ahead, box = self.ahead(h), ctx.routes[h].box_entry_m
        if ahead and s < box:
            j = ahead[0]
            lead = (lambda ys: self.earliest(j, ys, automated)) if self.flags[j] else (lambda ys: automated(j, ys))
            steps = behind_leader(steps, xs_m, box, ctx.vehicle_length_m, lead, ctx.dt_s, ctx.v_max_mps)
        return steps

    def first(self, h: int, automated: Earliest, cache: bool = True) -> np.ndarray:
        """Per tile, the first step human h may hold it (NEVER where it cannot get)."""
        if cache and h in self._cache:
            return self._cache[h]
        front = self.obs.route_pos[h] if self.obs.status_codes[h] == DRIVING else 0.0
        cover = self.cover[h]
        live = cover.s_out_m >= front
        tiles, s_in = cover.tiles[live], cover.s_in_m[live]
        k_in = self.earliest(h, s_in, automated) - 1
        first = np.where(k_in >= NEVER - 1, NEVER,
                         np.maximum(np.floor(k_in - self.buffer_steps[tiles]), self.step)).astype(np.int64)
        out = np.full(self.n_tiles, NEVER, dtype=np.int64)
        np.minimum.at(out, tiles, first)
        if cache:
            self._cache[h] = out
        return out

    def block(self, i: int, automated: Earliest) -> np.ndarray:
        """Per tile, the first step any human not behind i on its arm may hold it."""
        key = ("block", i)
        if key not in self._cache:
            firsts = [self.first(h, automated) for h in self.live() if i not in self.ahead(h)]
            self._cache[key] = (np.minimum.reduce(firsts) if firsts
                                else np.full(self.n_tiles, NEVER, dtype=np.int64))
        return self._cache[key]

    def before_block(self, i: int, automated: Earliest, tiles: np.ndarray, last: np.ndarray) -> np.ndarray:
        """For rows of per-tile last steps (R, T) on `tiles`: whether commanded vehicle i is out of every
        tile before any human not behind it may hold it."""
        return (last < self.block(i, automated)[tiles]).all(axis=-1)

    def clear_of(self, i: int, cells: tuple[np.ndarray, np.ndarray], owner: np.ndarray, automated: Earliest,
                 following: Earliest, hi_m: np.ndarray, lo_m: np.ndarray, spacing_m: float,
                 committed: Committed) -> bool:
        """Whether commanded vehicle i may take the (step, tile) `cells` and move on between `hi_m` and
        `lo_m` (from now): no cell is held when a human driver may be in its tile, it keeps its spacing
        to each human it shares a lane with, and the humans behind it on its arm, free to follow it from
        now on (`following`: the bounds with i's new reservation), can get into no tile of the table
        `owner` before the vehicles holding it (other than those they follow) have left, and keep their
        spacing on an exit lane they share with another committed vehicle (`committed`)."""
        steps, tiles = cells
        if (steps >= self.block(i, automated)[tiles]).any():
            return False
        for h in self.behind(i):
            if held_after(owner, self.first(h, following, cache=False), set(self.ahead(h))):
                return False
            if not self._spaced_from_committed(h, following, committed, spacing_m):
                return False
        return self.spaced(i, hi_m, lo_m, spacing_m, automated)

    def _spaced_from_committed(self, h: int, bounds: Earliest, committed: Committed, spacing_m: float) -> bool:
        """Human h, within `bounds`, keeps the spacing to every committed vehicle from another arm whose exit
        lane it shares (`spaced_from_human`, the commanded vehicle's positions from `committed`)."""
        routes, rh, status = self.ctx.routes, self.ctx.routes[h], self.obs.status_codes
        if status[h] != DRIVING:
            return True
        held = [(rj, committed(j)) for j, rj in enumerate(routes) if not self.flags[j] and status[j] == DRIVING
                and rj.destination == rh.destination and rj.origin != rh.origin]
        held = [(rj, edges) for rj, edges in held if edges is not None]
        if not held:
            return True
        fast, slow = self.track(h, max(len(hi) for _, (hi, _) in held), bounds, cache=False)
        length = self.ctx.vehicle_length_m
        return all(spaced_from_human(hi, lo, fast[:len(hi)], slow[:len(hi)], rj, rh, False, length, spacing_m)
                   for rj, (hi, lo) in held)

    def behind(self, i: int) -> list[int]:
        """The humans behind i on its arm."""
        return [h for h in self.live() if i in self.ahead(h)]

    def spaced(self, i: int, hi_m: np.ndarray, lo_m: np.ndarray, spacing_m: float, automated: Earliest) -> bool:
        """`spaced_from_human` for commanded vehicle i against every human driving on a lane it shares."""
        routes, length = self.ctx.routes, self.ctx.vehicle_length_m
        for h in self.live():
            rh, ri = routes[h], routes[i]
            ahead = h in self.ahead(i)
            if self.obs.status_codes[h] != DRIVING or not (ahead or rh.destination == ri.destination):
                continue
            fast, slow = self.track(h, len(hi_m), automated)
            if not spaced_from_human(hi_m, lo_m, fast, slow, ri, rh, ahead, length, spacing_m):
                return False
        return True

    def track(self, h: int, n: int, bounds: Earliest, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Human h's fastest and slowest positions over the next n - 1 steps (the first is now): full
        acceleration, held back behind the vehicle ahead of it on its arm as `earliest` is under `bounds`
        (a human stuck behind a commanded vehicle waiting at its line gets no further than that vehicle's
        rear), and braking at its hardest and then standing. `cache`: `bounds` are this step's own."""
        key = ("track", h)
        if cache and key in self._cache and len(self._cache[key][0]) >= n:
            fast, slow = self._cache[key]
            return fast[:n], slow[:n]
        ctx, obs = self.ctx, self.obs
        s, v, dt, route = obs.route_pos[h], obs.speed[h], ctx.dt_s, ctx.routes[h]
        fast = s + dt * np.cumsum(go_speeds(v, self.accel_mps2, dt, ctx.v_max_mps, 0.0, n - 1))
        if self.ahead(h) and s < route.box_entry_m and n > 1:
            xs = np.arange(s, route.length_m + _TRACK_GRID_M, _TRACK_GRID_M)  # the same whatever n
            steps = self.earliest(h, xs, bounds)
            beyond = steps.searchsorted(self.step + np.arange(1, n), side="right")  # first x out of reach
            held = beyond < len(xs)
            fast[held] = np.minimum(fast[held], xs[beyond[held]])
        slow = np.concatenate(([s], brake_positions(s, v, self.decel_mps2, dt, 1.0)))
        out = np.concatenate(([s], fast)), padded(slow, n)[:n]
        if cache:
            self._cache[key] = out
        return out


def commanded_earliest(step: int, track: Callable[[int], tuple[int, np.ndarray] | None],
                       line_m: Callable[[int], float]) -> Earliest:
    """A coordinator's lower bound on the step at which its vehicle j's front reaches each position: along
    the fastest positions it holds (`track(j)`: start step and positions) where it holds a reservation,
    else now up to its line and never beyond it."""
    def at(j: int, ys: np.ndarray) -> np.ndarray:
        held = track(j)
        if held is not None:
            return held[0] + held[1].searchsorted(ys, side="left")
        return np.where(ys > line_m(j) + 1e-6, NEVER, step)
    return at


def held_after(owner: np.ndarray, first: np.ndarray, followed: set[int]) -> bool:
    """Whether any tile of the reservation table `owner` is held, by a vehicle not in `followed`, at or
    after its `first` step."""
    for t in np.flatnonzero(first < NEVER).tolist():
        col = owner[first[t]:, t]
        held = col[col >= 0]
        if len(held) and not set(held.tolist()) <= followed:
            return True
    return False


def spaced_from_human(hi_m: np.ndarray, lo_m: np.ndarray, fast_m: np.ndarray, slow_m: np.ndarray, mine: RoutePath,
                      theirs: RoutePath, ahead_on_arm: bool, length_m: float, spacing_m: float) -> bool:
    """Whether a commanded vehicle's positions from now (fastest `hi_m`, slowest `lo_m`; NaN once it has
    left) keep the spacing to a human's (`fast_m`, `slow_m`, `Humans.track`) on the lane they share:
    behind its slowest on the arm where the human is ahead (on the whole route where it is the same),
    and on a shared exit lane either behind its slowest or ahead of its fastest throughout."""
    n = min(len(hi_m), len(fast_m))
    hi, lo, fast, slow = hi_m[:n], lo_m[:n], fast_m[:n], slow_m[:n]
    live = ~np.isnan(hi)
    if ahead_on_arm:
        on = live if mine.route_id == theirs.route_id else live & (slow - length_m < theirs.box_entry_m)
        if (hi[on] > slow[on] - spacing_m + 1e-9).any():
            return False
    if mine.destination == theirs.destination and mine.origin != theirs.origin:
        x_hi, x_lo = hi - mine.box_exit_m, lo - mine.box_exit_m
        x_fast, x_slow = fast - theirs.box_exit_m, slow - theirs.box_exit_m
        near = live & ((x_hi >= -length_m) | (x_fast >= -length_m))
        return bool((x_hi[near] <= x_slow[near] - spacing_m + 1e-9).all()
                    or (x_fast[near] <= x_lo[near] - spacing_m + 1e-9).all())
    return True
