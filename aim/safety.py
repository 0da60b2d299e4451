"""A safety filter around any controller: its accelerations are kept while a collision-free future is.

The invariant, checked for the state after every step. Each driving vehicle is either

- free: braking at the limit b from now on it stops before its entry line (`stop_margin_m` short of
  it) and a spacing behind the least positions its leader on the arm can be at; and, while vehicles are
  still to enter its arm, its queue (the free vehicles at the arm's back) can let each of them in: with
  every vehicle of the queue accelerating as far as it can while able to stop before its line and
  behind the least future of the one ahead (the first: of the committed or human vehicle ahead of the
  queue), each entrant can, at its entry, stop a spacing behind the last (`_lets_in`); or
- committed: it holds a reservation (tiles x steps, with a static buffer, and time buffers under noise)
  of every position between the two edges of its tube: the fast edge, full acceleration from where it
  committed (noise at its bound on every step), and the slow edge, `commit_min_accel_mps2` from there
  until it has cleared the box's tiles, then that speed held after a pause of `exit_slack_s`. Or, offered when
  that tube was refused (no noise), both edges are one of AIM's slow profiles from where it committed
  (the slow edge with the same pause once the box is cleared).
  It is inside its tube, and the tubes of vehicles on a shared lane keep their spacing.

A free vehicle never enters the box and a committed one only inside a tube no other tube overlaps, so
no two footprints meet while the invariant holds. Why the filter can always keep it:

- braking keeps a free vehicle free: its braking future can only shrink, and its followers' bounds
  were taken against exactly the least future of it. With entrants due behind its queue, it is instead
  raised to the least acceleration that keeps the queue able to let them in, as far as its line and
  its leader allow. One exists while the invariant holds: the queue's own witness, each of its vehicles
  accelerating as far as it can, is one for every vehicle in turn, front first, the ones ahead as
  already decided; a front vehicle the queue needs beyond where it can stop asks for the box;
- accelerating keeps a committed vehicle in its tube: the slow edge never outruns full acceleration;
- every constraint is monotone in the vehicle's own acceleration, so the accelerations that keep it
  form an interval; the filter keeps the proposal if it lies inside and otherwise moves it to the
  nearer end (the least change);
- a free vehicle whose proposal would carry it past the point from which it can still stop asks for a
  reservation of its tube from where it is, and goes on unchanged when it gets one;
- an offered profile is followed exactly (its accelerations are within the limits, and the simulator
  integrates as it was built), and it never falls behind the vehicle's braking future, which is what
  the vehicles behind it were kept clear of: committing to it keeps them free. The next entrant was
  kept clear of i accelerating away, which a slow profile need not do: a profile is offered only if
  the rest of i's queue can still let its entrants in behind it.
  At the point from which it can still stop, the alternative to a profile is braking at the limit,
  which leaves the vehicles behind less room than any profile does.
- `early_offers` (off by default: it overrides proposals that keep the invariant, so the filter is
  then no longer least restrictive) gives the last vehicle on its arm its earliest free profile as
  soon as its tube is refused, slowing early and gently as AIM's own requests do. Only the last: a
  slow profile ahead of a free vehicle could squeeze it between the profile and the next entrant.

Human drivers (mixed traffic) are not corrected: a tube is reserved only if it keeps out of their way
(`aim/humans.py`, `_clear_of_humans`), so no footprint meets theirs either.

Liveness: a committed vehicle's slow edge leaves the route in bounded time, and its reservation goes
with it (a tile's cells are given back as soon as the vehicle has passed them), so a free vehicle that
the inner controller wants to move gets a reservation once the box in front of it is free. A vehicle
the inner controller itself holds still is moved by the filter only as far as the entrants behind it
need room: then it waits where it was held. One that it only crawls towards its line (random
accelerations do: their mean is 0) would ask for the box only once it could no longer stop, which it
may not reach within the episode; so once a free vehicle has driven `patience_s`, any proposal to
speed up asks for its tube, and granted it crosses at once. This overrides proposals that kept the
invariant, and only those of a vehicle that long on the road.

Noise (executed speed x (1 + u), |u| <= `speed_noise`): the next step is judged at both ends of the
bound exactly; the fast edge compounds the bound step after step (exact, as the dynamics are
monotone); the braking futures and the slow edge scale each step's nominal speed by 1 -+ u and keep
`noise_sigmas` of the spread of independent draws besides. The slow edge's margin stops growing once
the box is cleared (`_noise_margin`), and the tube runs until the lowered edge has left the route.
Two free vehicles braking one behind the other, or a vehicle and the entrant behind it, draw their
noise independently, so their spacing may instead keep `noise_sigmas` of the spread of the difference
of their stops (sqrt(s_i^2 + s_j^2) rather than s_i + s_j).
Noise that stays at its bound step after step is beyond what any controller can answer: at speed v
braking changes the executed speed by (v - b dt)(1 + u) - v, which is >= 0 for v >= b dt (1 + u) / u
(7.65 m/s at u = 0.02, b = 1.5 m/s^2, dt = 0.1 s). Two gaps are known and counted rather than hidden:
where no acceleration keeps the invariant (an arm with more vehicles than it can queue and none let into
the box, or a vehicle pushed out by noise, also behind a tube that has ended), the filter brakes a free
vehicle (one whose queue cannot let its entrants in goes as fast as its line and leader allow) or
accelerates a committed one, and counts the vehicle-step in `filter_infeasible`. The free vehicle
ahead of one so counted is then held to leave it room to stop, where its own line and leader allow.
docs: README, "The safety filter".
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from aim.manager import ReservationTable, offer_grid, slow_choices, slow_profiles
from aim.tiles import network_coverage
from sumo_bridge.errors import ConfigError
from aim.humans import Earliest, Humans, commanded_earliest
from aim.kinematics import (brake_positions, brake_spread_m, go_positions, go_spread_m, next_speed, padded,
                            slow_edge, stop_distance_m)
from sumo_bridge.types import DRIVING, WAITING, Controller, EpisodeContext, Observation

FILTER_SUFFIX = "+filter"
VALIDATED_SPEED_NOISE = 0.03
"""The largest velocity noise bound at which the filter was validated collision-free; beyond it the
statistical gap of its guarantee grows fast (docs/design.md, "The safety filter"), so the command
line warns."""
VALIDATED_ENTRY_SPEED_MPS = 10.0
VALIDATED_HEADWAY_S = 2.0
"""Under velocity noise the filter was validated with vehicles entering at up to this speed, at least
this far apart on an arm (the scenarios' defaults): a faster entrant starts closer to being unable to
stop before its line by the noise margins, a closer one closer to the vehicle ahead."""
_MARGIN_REACH_M = 40.0
"""How far beyond the route's end the filter first builds a slow edge under noise [m]: more than the
noise margin's cap in all but the rarest tubes (`_noise_margin`), so the edge is rarely built twice."""
_OFFER_CHUNK = 8
"""Slow profiles built per numpy call while a refused vehicle looks for its earliest free one."""


@dataclass(frozen=True)
class FilterConfig:
    """The safety filter's margins; tiles and time buffers as AIM's (AIM4's), the static buffer smaller."""

    commit_slack_s: float = 0.0
    """How far behind its least-progress crossing a committed vehicle may fall [s]."""
    exit_slack_s: float = 0.5
    """Once a committed vehicle has cleared the box's tiles it may fall this far behind its slow edge [s]:
    freedom on the exit lane that costs no reserved tile time, only spacing to those that follow it."""
    commit_min_accel_mps2: float = 1.5
    """A committed vehicle keeps ahead of accelerating at this (at most the env's acceleration limit)
    from where it committed until its rear has cleared the box, then of holding that speed: the inner
    controller's freedom once committed, paid for in reserved time (the slow edge of the tube)."""
    stop_margin_m: float = 0.5
    """A free vehicle stops this far before its entry line [m]."""
    follow_gap_m: float = 1.0
    """Least bumper-to-bumper gap to the vehicle ahead on a shared lane [m]."""
    tile_m: float = 1.0
    static_buffer_m: float = 0.1
    """Widens the footprint whose tiles a route covers [m]. The coverage already widens each stretch by a
    sample, so this only absorbs the footprint model's error against the simulator's shapes."""
    time_buffer_inner_s: float = 0.1
    time_buffer_edge_s: float = 0.25
    """AIM's (AIM4's) time buffers of inner and edge tiles [s], applied under velocity noise only: there
    they absorb draws beyond the `noise_sigmas` the tube's edges keep. Without noise a committed vehicle
    is inside its tube by construction, so a buffer would add no safety, only reserved time."""
    sample_m: float = 0.05
    commit_retry_s: float = 0.2
    """A free vehicle refused a reservation asks again after this long [s]."""
    patience_s: float = 30.0
    """Liveness: a free vehicle that has driven this long asks for a reservation whenever its inner
    controller proposes to speed up, not only once it would pass the point from which it can still
    stop, and once granted follows its tube. Else an inner controller that crawls up to the line (as
    random accelerations do) keeps its vehicle out of a free box for as long as it crawls. 0: never [s]."""
    offers: bool = True
    """Without velocity noise, a free vehicle refused the tube of accelerating is offered the earliest
    free of AIM's slow profiles instead (slow to a hold speed at the limit, hold it, accelerate so as
    to reach the line at one of `arrival_speed_fractions` x v_max), then follows it exactly: its tube
    is that one trajectory. Under noise a single trajectory cannot be followed, so none is offered."""
    early_offers: bool = False
    """With offers, the last vehicle on its arm, free, is offered a profile as soon as its accelerating
    tube is refused, not only when its proposal would pass the point from which it can still stop.
    Shorter episodes, but no longer least restrictive: it overrides proposals that keep the invariant."""
    offer_speed_step_mps: float = 0.5
    """Spacing of the hold speeds an offer may slow to, from this up to v_max [m/s]."""
    arrival_speed_fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)
    """Speeds, as fractions of v_max, at which an offered profile reaches the entry line."""
    noise_sigmas: float = 4.0
    """Under velocity noise the braking distances and the slow edge keep this many standard deviations
    of the noise's spread (independent draws each step) beyond their values at the noise's bound."""
    human_accel_mps2: float = 1.5
    """The most a human driver accelerates, as the filter assumes (the suite's SUMO drivers' accel)."""
    human_decel_mps2: float = 4.5
    """The hardest a human driver brakes, as the filter assumes (their emergency decel)."""
    check_invariant: bool = False
    """Test mode: raise InvariantError when a state breaks the invariant that the filter had not
    already counted as infeasible."""

    def __post_init__(self) -> None:
        if not self.arrival_speed_fractions or any(not 0 < f <= 1 for f in self.arrival_speed_fractions):
            raise ConfigError(f"filter.arrival_speed_fractions must be a non-empty list of values in (0, 1], "
                              f"got {list(self.arrival_speed_fractions)}")
        for name in ("tile_m", "sample_m", "commit_retry_s", "commit_min_accel_mps2", "offer_speed_step_mps",
                     "human_accel_mps2", "human_decel_mps2"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"filter.{name} must be > 0, got {getattr(self, name)}")
        for name in ("patience_s", "commit_slack_s", "exit_slack_s", "noise_sigmas", "stop_margin_m", "follow_gap_m",
                     "static_buffer_m", "time_buffer_inner_s", "time_buffer_edge_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"filter.{name} must be a finite number >= 0, got {value}")


def envelope_warning(speed_noise: float, entry_speed_mps: float, min_headway_s: float | None) -> str | None:
    """The warning for a filtered controller run outside the settings it was validated in, or None within
    them: noise beyond `VALIDATED_SPEED_NOISE`, or, under noise, entries faster or (single interactions:
    `min_headway_s` not None) closer than the validated ones."""
    if speed_noise > VALIDATED_SPEED_NOISE + 1e-12:
        return (f"the safety filter was validated up to speed noise {VALIDATED_SPEED_NOISE}; at {speed_noise:g} "
                f"its guarantee no longer holds and filtered controllers may collide (docs/design.md)")
    outside = [f"entry_speed_mps {entry_speed_mps:g}"] if entry_speed_mps > VALIDATED_ENTRY_SPEED_MPS + 1e-12 else []
    if min_headway_s is not None and min_headway_s < VALIDATED_HEADWAY_S - 1e-12:
        outside.append(f"min_headway_s {min_headway_s:g}")
    if speed_noise > 0 and outside:
        return (f"under speed noise the safety filter was validated with entries at up to "
                f"{VALIDATED_ENTRY_SPEED_MPS:g} m/s, at least {VALIDATED_HEADWAY_S:g} s apart on an arm; with "
                f"{' and '.join(outside)} filtered controllers may collide (docs/design.md)")
    return None


class InvariantError(AssertionError):
    """A state the filter let happen breaks its invariant (raised only with `check_invariant`)."""


class Tube:
    """A committed vehicle's reserved positions: fast edge `hi` and slow edge `lo` at steps
    `start`, `start` + 1, ... (both run until the slow edge has left the route). `lo_speed[k]` bounds
    the slow edge from step k on: it never moves on faster than full acceleration from that speed."""

    __slots__ = ("start", "hi", "lo", "lo_speed", "end", "offered", "hi_list", "lo_list", "lo_speed_list", "track",
                 "hi_on", "n_lo", "n_speeds")

    def __init__(self, start: int, hi: np.ndarray, lo: np.ndarray, lo_speed: np.ndarray, route_m: float,
                 offered: bool = False) -> None:
        n = max(len(hi), len(lo))
        self.start = start
        self.offered = offered
        """One of the slow profiles, offered when accelerating was refused."""
        self.hi = padded(hi, n)
        self.lo = padded(lo, n)
        self.lo_speed = lo_speed
        self.end = start + n - 1
        self.hi_list, self.lo_list = self.hi.tolist(), self.lo.tolist()
        self.lo_speed_list = lo_speed.tolist()
        """The edges as lists, for the per-step checks in plain floats."""
        self.hi_on = int(self.hi.searchsorted(route_m, side="left"))
        """Steps from `start` while the fast edge is still on the route (`route_m` long)."""
        self.n_lo, self.n_speeds = len(self.lo_list), len(self.lo_speed_list)
        self.track: tuple[int, list[float], list[float]] | None = None
        """What it leaves a queue behind it (`Supervisor._lead_track`), once asked."""

    def at(self, step: int, n: int, edge: str) -> np.ndarray:
        """`n` positions of one edge from `step`; NaN where the tube has ended (the vehicle is gone)."""
        arr = self.hi if edge == "hi" else self.lo
        k = step - self.start
        out = np.full(n, np.nan)
        part = arr[max(k, 0):max(k, 0) + n]
        out[:len(part)] = part
        return out


@dataclass
class Queue:
    """The free commanded vehicles at the back of an arm (front first), the vehicle ahead of them (None if
    none), and the vehicles still to enter the arm behind them (`Supervisor._queues`)."""

    members: list[int]
    lead: int | None
    entrants: list[int]


@dataclass
class Stats:
    """Per episode: driving vehicle-steps, those whose acceleration changed, the changes' sum, and the
    vehicle-steps where no acceleration kept the invariant."""

    steps: int = 0
    changed: int = 0
    change_sum_mps2: float = 0.0
    infeasible: int = 0

    def metrics(self) -> dict[str, float]:
        return {"interventions": self.changed / self.steps if self.steps else 0.0,
                "mean_correction_mps2": self.change_sum_mps2 / self.changed if self.changed else 0.0,
                "filter_infeasible": self.infeasible}


class Supervisor:
    """The invariant's bookkeeping for one episode and the correction of a step's accelerations."""

    def __init__(self, cfg: FilterConfig = FilterConfig()) -> None:
        self.cfg = cfg

    # ---- set-up ------------------------------------------------------------------------------------
    def reset(self, ctx: EpisodeContext) -> None:
        self.ctx = ctx
        c = self.cfg
        self._dt, self._vmax = ctx.dt_s, ctx.v_max_mps
        self._b, self._u = ctx.accel_limit_mps2, ctx.speed_noise
        """The episode's step, speed limit, braking limit and noise bound, for the per-step checks."""
        grid, coverage = network_coverage(ctx.scenario.network, list(ctx.network_routes), c.tile_m,
                                          ctx.vehicle_length_m, ctx.vehicle_width_m, c.static_buffer_m, c.sample_m)
        self.cover = [coverage[(r.origin, r.destination)] for r in ctx.routes]
        edge = grid.is_edge()
        noisy = ctx.speed_noise > 0
        self.buffer_steps = np.where(edge, c.time_buffer_edge_s, c.time_buffer_inner_s) / ctx.dt_s * noisy
        self.table = ReservationTable(grid.n_tiles)
        n = len(ctx.routes)
        self.tubes: list[Tube | None] = [None] * n
        self.held: list[tuple[np.ndarray, ...] | None] = [None] * n
        """Per committed vehicle, its reserved cell ranges by stretch end: (end [m], tile, first step,
        last step), sorted by end, and how many of them have been given back."""
        self.released = [0] * n
        self.release_at = [math.inf] * n
        """Per committed vehicle, the end of the next stretch whose cells it gives back [m]."""
        self.stats = Stats()
        self.spacing_m = ctx.vehicle_length_m + self.cfg.follow_gap_m
        self.slack_steps = int(round(self.cfg.commit_slack_s / ctx.dt_s))
        self.entry_steps = [int(round(v.entry_time_s / ctx.dt_s)) for v in ctx.scenario.vehicles]
        self.next_commit = [0] * n
        self.first_step = [-1] * n
        """Per vehicle, the first step it was seen driving (`patience_s`)."""
        self.patience_steps = int(round(c.patience_s / ctx.dt_s))
        self.retry_steps = max(1, int(round(self.cfg.commit_retry_s / ctx.dt_s)))
        self.offer_holds, self.offer_arrivals = offer_grid(ctx.v_max_mps, c.offer_speed_step_mps,
                                                           c.arrival_speed_fractions)
        self._flagged: set[int] = set()
        vmax = ctx.v_max_mps
        self.far_room_m = vmax * ctx.dt_s + self._stop_far(vmax)
        """Room beyond which a vehicle can stop even from v_max after the next step [m]."""
        bd = ctx.accel_limit_mps2 * ctx.dt_s
        pieces = range(int(vmax / bd) + 1) if noisy else ()
        self.piece_starts_m = [m * bd * ctx.dt_s + self._stop_far(m * bd) for m in pieces]
        """Under noise, `_max_speed_within`'s distance at the first speed of each number of braking steps."""
        self.box_entry = [r.box_entry_m for r in ctx.routes]
        self.route_len = [r.length_m for r in ctx.routes]
        self.origins = [r.origin for r in ctx.routes]
        self.lines = [r.box_entry_m - c.stop_margin_m for r in ctx.routes]
        self.entry_speeds = [v.entry_speed_mps for v in ctx.scenario.vehicles]
        by_env = ctx.speed_noise <= 0 and ctx.hold_gap_m >= c.follow_gap_m
        self.room_by_env = [by_env and held for held in ctx.held_on_entry or (False,) * n]
        """Per vehicle: the env, not its queue, keeps it room to enter (`_lets_in`)."""
        """Per vehicle, for the per-step checks in plain floats."""
        self.humans = Humans(ctx, self.cover, self.buffer_steps, grid.n_tiles, c.human_accel_mps2, c.human_decel_mps2)
        """The human drivers: never corrected, kept out of the way of (`_clear_of_humans`)."""
        self.human = self.humans.flags

    # ---- each step ---------------------------------------------------------------------------------
    def correct(self, obs: Observation, proposed: np.ndarray) -> np.ndarray:
        """The accelerations to command: each proposal kept where it keeps the invariant, else the nearest
        one that does."""
        ctx = self.ctx
        lim, dt, vmax = ctx.accel_limit_mps2, ctx.dt_s, ctx.v_max_mps
        step = int(round(obs.time_s / dt))
        driving = [i for i, st in enumerate(obs.status_codes) if st == DRIVING]
        self._release(obs, driving, step)
        if self.cfg.check_invariant:
            self._assert_invariant(obs, driving, step)
        self._was_flagged, self._flagged = self._flagged, set()
        self._step, self._obs, self._futures, self._future_lists = step, obs, {}, {}
        self._decided, self._uppers, self._tracks, self._room_memo = {}, {}, {}, {}
        pos, entry, human = obs.route_pos, self.box_entry, self.human
        order = sorted(driving, key=lambda i: entry[i] - pos[i])
        if self.humans:
            order = [i for i in order if not human[i]]
            self.humans.begin(obs, step)
        leaders = self._leaders(obs, driving)
        if self.cfg.check_invariant:
            self._assert_queues()
        props, out, stats = proposed.tolist(), [0.0] * len(obs.status_codes), self.stats
        speed, tubes, n_props = obs.speed, self.tubes, len(props)
        decided = self._decided
        first = self.first_step
        for i in order:
            if first[i] < 0:
                first[i] = step
            a_p = props[i] if i < n_props else 0.0
            v = speed[i]
            a_p = 0.0 if a_p != a_p else (lim if a_p > lim else (-lim if a_p < -lim else a_p))
            a_p = _carried_out(v, a_p, dt, vmax)
            a = self._committed_accel(i, a_p) if tubes[i] is not None else self._free_accel(i, a_p, leaders)
            if a != a_p:
                a = _carried_out(v, a, dt, vmax)
            out[i] = decided[i] = a
            if abs(a - a_p) > 1e-9:
                stats.changed += 1
                stats.change_sum_mps2 += abs(a - a_p)
        stats.steps += len(order)
        return np.array(out)

    def _leaders(self, obs: Observation, driving: list[int]) -> dict[int, int]:
        """Each driving vehicle's nearest driving vehicle ahead on its arm; and, kept for this step, the
        queue at the back of each arm that vehicles are still to enter (`_queues`)."""
        origins, pos, out, arms = self.origins, obs.route_pos, {}, {}
        for i in sorted(driving, key=pos.__getitem__, reverse=True):
            on_arm = arms.setdefault(origins[i], [])
            if on_arm:
                out[i] = on_arm[-1]
            on_arm.append(i)
        self._followed = set(out.values()) if self.cfg.early_offers else set()  # only early offers ask
        self._followers = {j: i for i, j in out.items()}
        self._leader_of = out
        self._queues(obs, arms)
        return out

    # ---- a free vehicle ----------------------------------------------------------------------------
    def _free_accel(self, i: int, a_p: float, leaders: dict[int, int]) -> float:
        lim = self._b
        leader = leaders.get(i)
        stop_max = self._stop_bound(i, self.lines[i])
        lead_ok = leader is None or self._behind_one(i, leader, a_p)
        room, queued = self._room_behind(i)
        front_free = leader is None or self.tubes[leader] is not None or self._gone_in(leader)
        if (self.cfg.early_offers and front_free and i not in self._followed and self._offering()
                and self._step >= self.next_commit[i] and self._fits(i, self._accelerating_tube(i)) is None):
            self.next_commit[i] = self._step + self.retry_steps
            if self._offer(i):  # it would have to wait: the earliest free profile, from here
                return self._committed_accel(i, a_p)
        low_ok = a_p <= stop_max and lead_ok and (room is None or room(a_p))
        eager = a_p > 0 and self.patience_steps and self._step - self.first_step[i] >= self.patience_steps
        if low_ok and not eager:
            return a_p
        if front_free and (a_p > stop_max or eager) and self._step >= self.next_commit[i]:
            if self._commit(i):
                return self._committed_accel(i, a_p)
            self.next_commit[i] = self._step + self.retry_steps
        if low_ok:
            return a_p
        upper = min(stop_max, a_p if lead_ok else self._leader_bound(i, leader, a_p))
        if upper < -lim - 1e-6:
            self._flag(i)
            return -lim
        a = max(min(a_p, upper), -lim)
        if room is not None and not room(a):
            top = min(stop_max, lim)  # raised, if need be, as far as the line and the leader allow
            if leader is not None and top >= -lim:
                top = self._leader_bound(i, leader, top)
            low = _smallest(room, a, top) if top >= a else None
            if low is not None:
                return low
            if queued and front_free and self._step >= self.next_commit[i]:
                if self._commit(i):  # the queue behind needs it beyond where it can stop: it asks for the box
                    return self._committed_accel(i, a_p)
                self.next_commit[i] = self._step + self.retry_steps
            if queued:
                self._flag(i)  # the vehicles ahead come first; it leaves the ones behind what room it can
            return max(a, min(top, lim))
        return a

    def _room_behind(self, i: int):
        """What i must leave the vehicles behind it, as a test of its acceleration, and whether that is its
        queue's: room for the entrants still to come onto its arm (`_queue_room`), or, for a follower the
        filter found no safe action for last step (its invariant already broken), room to stop behind i
        braking from the next step; None if neither."""
        queue = self._queue_of.get(i)
        if queue is not None:
            return (lambda a: self._queue_room(i, queue, a)), True
        f = self._followers.get(i)
        if f is None or f not in self._was_flagged or self.tubes[f] is not None:
            return None, False
        return (lambda a: self._room_for_follower(i, f, a)), False

    def _room_for_follower(self, i: int, f: int, a: float) -> bool:
        """After this step at a (slowest noise), f braking at the limit from its next step (fastest noise)
        stops a spacing behind where i, braking from then on, can stop: `_behind_one`'s test of a free
        leader, with i's next state as the leader's."""
        u = self.ctx.speed_noise
        s1, v1 = self._one_step(i, a, -u)
        return self._brakes_behind(*self._one_step(f, -self.ctx.accel_limit_mps2, u), s1, v1)

    def _brakes_behind(self, s_back: float, v_back: float, s_front: float, v_front: float) -> bool:
        """Braking at the limit from (s_back, v_back) keeps a spacing behind braking from (s_front,
        v_front): both brake, so the closest they come is now or where they stop (`_pair_clear` under noise)."""
        if s_back > s_front - self.spacing_m + 1e-9:
            return False
        if s_back + self._stop_far(v_back) <= s_front + self._stop_near(v_front) - self.spacing_m + 1e-9:
            return True
        return self._pair_clear(s_back, v_back, s_front, v_front)

    def _flag(self, i: int) -> None:
        self.stats.infeasible += 1
        self._flagged.add(i)

    def _one_step(self, i: int, a: float, u: float) -> tuple[float, float]:
        obs, dt = self._obs, self._dt
        v1 = next_speed(obs.speed[i], a, dt, self._vmax, u)
        return obs.route_pos[i] + v1 * dt, v1

    def _stop_far(self, v: float, other_sigma_m: float = 0.0) -> float:
        """The longest braking distance from v: speeds at the top of the noise bound, plus
        `noise_sigmas` of the noise's spread; with `other_sigma_m`, of the spread of its difference from
        another vehicle's independent stop of that spread (the pair's spacing, `_pair_clear`)."""
        u, b, dt = self._u, self._b, self._dt
        if u <= 0:
            return stop_distance_m(v, b, dt, 1.0)
        sigma = brake_spread_m(v, b, dt, u)
        if other_sigma_m > 0:
            sigma = math.hypot(sigma, other_sigma_m)
        return stop_distance_m(v, b, dt, 1.0 + u) + self.cfg.noise_sigmas * sigma

    def _stop_near(self, v: float) -> float:
        """The shortest braking distance from v, the same way."""
        u = self._u
        if u <= 0:
            return self._stop_far(v)
        b, dt = self._b, self._dt
        return max(0.0, stop_distance_m(v, b, dt, 1.0 - u) - self.cfg.noise_sigmas * brake_spread_m(v, b, dt, u))

    def _stop_bound(self, i: int, stop_at_m: float, other_sigma_m: float = 0.0) -> float:
        """The largest acceleration after which i, braking, stops by `stop_at_m` (fastest noise, the
        spread as `_stop_far`'s); -inf if none does."""
        u, vmax, dt = self._u, self._vmax, self._dt
        room = stop_at_m - self._obs.route_pos[i]
        far_room = self.far_room_m
        if other_sigma_m > 0:
            far_room = vmax * dt + self._stop_far(vmax, other_sigma_m)
        if room >= far_room:  # it can stop from v_max
            return math.inf
        v1 = self._max_speed_within(room, other_sigma_m)
        if v1 < 0:
            return -math.inf
        if v1 >= vmax:
            return math.inf
        return (v1 / (1.0 + u) - self._obs.speed[i]) / dt

    def _max_speed_within(self, room_m: float, other_sigma_m: float = 0.0) -> float:
        """The largest speed v1 with v1 dt + `_stop_far`(v1) <= room_m (-1 if the room is negative).
        Under noise the spread depends on the number m of braking steps alone, so the distance is linear
        in v1 for each m and jumps up where m grows: search m, then solve its piece."""
        b, dt, u = self._b, self._dt, self._u
        if u <= 0:
            return _max_speed_stopping_within(room_m, b, dt, 1.0)
        ctx = self.ctx
        if room_m < -1e-6:
            return -1.0
        fits = lambda v: v * dt + self._stop_far(v, other_sigma_m) <= room_m + 1e-9
        if not fits(0.0):
            return 0.0
        bd, vmax = b * dt, ctx.v_max_mps
        if other_sigma_m <= 0:  # the last m whose first speed fits
            low = bisect.bisect_right(self.piece_starts_m, room_m + 1e-9) - 1
        else:
            low, high = 0, int(vmax / bd)
            while low < high:
                mid = (low + high + 1) // 2
                low, high = (mid, high) if fits(mid * bd) else (low, mid - 1)
        m, start = low, low * bd
        sigma = brake_spread_m(start, b, dt, u)
        sigma = self.cfg.noise_sigmas * (math.hypot(sigma, other_sigma_m) if other_sigma_m > 0 else sigma)
        scale = 1.0 + u
        v = (room_m - sigma + scale * dt * bd * m * (m + 1) / 2) / (dt + scale * dt * m)
        v = min(max(v, start), (m + 1 - 2e-9) * bd, vmax)  # the last speed braking counts m steps for
        if fits(v):
            return v
        for _ in range(40):  # rounding at the piece's end: bisect between its start, which fits, and v
            mid = (start + v) / 2
            start, v = (mid, v) if fits(mid) else (start, mid)
        return start

    def _least_future(self, j: int) -> np.ndarray:
        """The least positions vehicle j can be at in the coming steps, whatever it is commanded."""
        if j not in self._futures:
            tube, ctx = self.tubes[j], self.ctx
            rest = tube.lo[self._step + 1 - tube.start:] if tube is not None else ()
            if len(rest):
                self._futures[j] = rest
            elif self.human[j]:  # braking at its hardest
                s, v = self._obs.route_pos[j], self._obs.speed[j]
                self._futures[j] = brake_positions(s, v, self.cfg.human_decel_mps2, ctx.dt_s, 1.0)
            else:  # free, or (pushed by noise) still on the route when its slow edge has left it
                s, v = self._obs.route_pos[j], self._obs.speed[j]
                self._futures[j] = brake_positions(s, v, ctx.accel_limit_mps2, ctx.dt_s, 1.0 - ctx.speed_noise)
        return self._futures[j]

    def _least_ends(self, j: int) -> tuple[float, float]:
        """Where j can be at the least next step, and where it can stop at the least (a free j)."""
        tube, dt = self.tubes[j], self._dt
        if tube is not None:
            k, lo = self._step + 1 - tube.start, tube.lo_list
            if k < len(lo):  # `_least_future`'s first and last
                return lo[k], lo[-1]
        s, v = self._obs.route_pos[j], self._obs.speed[j]
        if self.human[j]:
            b = self.cfg.human_decel_mps2
            return s + max(v - b * dt, 0.0) * dt, s + stop_distance_m(v, b, dt, 1.0)
        first = s + next_speed(v, -self._b, dt, self._vmax, -self._u) * dt
        return first, s + self._stop_near(v)

    def _behind_one(self, i: int, j: int, a: float) -> bool:
        """After this step at a (fastest noise), braking at the limit keeps i a spacing behind the least
        future of its leader j while j's rear is still on the arm (beyond that, i stopping before the line
        cannot reach it). Against a free leader both brake at the limit, so the closest they come is the
        next step or where they stop."""
        s1, v1 = self._one_step(i, a, self._u)
        stop = s1 + self._stop_far(v1)
        first, last = self._least_ends(j)
        if stop <= first - self.spacing_m + 1e-9:
            return True  # behind where j is next step; j never goes back
        if self.tubes[j] is None:
            if s1 > first - self.spacing_m + 1e-9:
                return False
            if stop <= last - self.spacing_m + 1e-9:
                return True
            return not self.human[j] and self._pair_clear(s1, v1, self._obs.route_pos[j], self._obs.speed[j])
        return self._behind_tube(j, s1, v1, stop)

    def _pair_clear(self, s_back: float, v_back: float, s_front: float, v_front: float) -> bool:
        """Under noise, braking at the limit from (s_back, v_back) stops a spacing behind braking from
        (s_front, v_front), with `noise_sigmas` of the spread of the difference of the two stops
        (independent draws) rather than of each: the weaker of the two ways a spacing is accepted."""
        if self._u <= 0:
            return False
        front_m, sigma_m = self._pair_front(s_front, v_front)
        return s_back + self._stop_far(v_back, sigma_m) <= front_m + 1e-9

    def _pair_front(self, s_front: float, v_front: float) -> tuple[float, float]:
        """For `_pair_clear`: where the vehicle behind must stop by, before its own spread, and the front
        vehicle's spread of its stop [m]."""
        ctx, u = self.ctx, self.ctx.speed_noise
        b, dt = ctx.accel_limit_mps2, ctx.dt_s
        return (s_front + stop_distance_m(v_front, b, dt, 1.0 - u) - self.spacing_m,
                brake_spread_m(v_front, b, dt, u))

    def _behind(self, i: int, j: int, a: np.ndarray) -> np.ndarray:
        """`_behind_one` for each candidate acceleration."""
        return np.array([self._behind_one(i, j, x) for x in a.tolist()], dtype=bool)

    def _behind_tube(self, j: int, s1: float, v1: float, stop_m: float) -> bool:
        """Braking at the limit from (s1, v1) stays a spacing behind committed j's least future, step by
        step while j's rear is on the arm. Both are non-decreasing, so the walk ends at the first step off
        the arm, once the braking has stopped clear of j, or once j is a spacing beyond `stop_m` (where
        the braking stops, as `_stop_far`, which the step-by-step sum never exceeds)."""
        ctx, u = self.ctx, self._u
        b, dt = self._b, self._dt
        tube = self.tubes[j]
        least, k = tube.lo_list, self._step + 1 - tube.start  # `_least_future`, read in place
        if k >= len(least):
            if j not in self._future_lists:
                self._future_lists[j] = self._least_future(j).tolist()
            least, k = self._future_lists[j], 0
        arm_end, gap, scale = ctx.routes[j].box_entry_m + ctx.vehicle_length_m, self.spacing_m, 1.0 + u
        braking = max(1, int(math.ceil(v1 / (b * dt))))
        mine, run, n = s1, 0.0, len(least) - k
        for t in range(max(braking + 1, n)):
            lead = least[k + t] if t < n else least[-1]
            if not lead < arm_end or stop_m + 1e-6 <= lead - gap:
                return True
            if 0 < t <= braking:
                run += max(v1 - t * b * dt, 0.0) * scale
                mine = s1 + dt * run
            if mine > lead - gap + 1e-9:
                return False
            if t >= braking:
                return True
        return True

    def _leader_bound(self, i: int, j: int, a_p: float) -> float:
        """The largest acceleration up to a_p that keeps i behind its leader j (-inf if none does)."""
        lim = self._b
        if self.tubes[j] is None:  # the next step's spacing and the stop: closed form
            first, last = self._least_ends(j)
            next_max = (first - self.spacing_m - self._obs.route_pos[i]) / self._dt
            u = self._u
            if next_max < -1e-9 / self._dt:  # `_behind_one`'s tolerance: a vehicle stopped a spacing behind is kept
                by_next = -math.inf
            else:
                by_next = (max(next_max, 0.0) / (1.0 + u) - self._obs.speed[i]) / self._dt
            by_stop = self._stop_bound(i, last - self.spacing_m)
            if u > 0 and not self.human[j]:  # or by the pair's spread (`_pair_clear`)
                pair_last, sigma_m = self._pair_front(self._obs.route_pos[j], self._obs.speed[j])
                by_stop = max(by_stop, self._stop_bound(i, pair_last, sigma_m))
            return min(by_next, by_stop, a_p)
        grid = np.linspace(-lim, a_p, 33)
        good = self._behind(i, j, grid)
        if not good[0]:
            return -math.inf
        last = len(good) - 1 - int(good[::-1].argmax())
        if last == len(good) - 1:
            return a_p
        fine = np.linspace(grid[last], grid[last + 1], 17)
        ok = self._behind(i, j, fine)
        return float(fine[len(ok) - 1 - int(ok[::-1].argmax())])

    # ---- the queue at the back of an arm -----------------------------------------------------------------
    def _queues(self, obs: Observation, arms: dict[str, list[int]]) -> None:
        """For each arm that vehicles are still to enter: its queue, the free commanded vehicles at its back
        (front first) behind the vehicle ahead of them (committed or human; none if none), and the entrants,
        in the order they enter (in continuous flow only the next: the env lets the others in behind it)."""
        self._queue_of: dict[int, Queue] = {}
        if WAITING not in obs.status_codes or self.ctx.entry_closed(obs.time_s):
            return
        waiting: dict[str, list[int]] = {}
        for j, st in enumerate(obs.status_codes):
            if st == WAITING:
                waiting.setdefault(self.origins[j], []).append(j)
        for arm, entrants in waiting.items():
            on_arm = arms.get(arm, [])
            k = len(on_arm)
            while k and self.tubes[on_arm[k - 1]] is None and not self.human[on_arm[k - 1]]:
                k -= 1
            if k == len(on_arm):
                continue  # nothing at the back of the arm to make room
            entrants = entrants[:1] if self.ctx.continuous else sorted(entrants, key=self.entry_steps.__getitem__)
            queue = Queue(on_arm[k:], on_arm[k - 1] if k else None, entrants)
            for m in queue.members:
                self._queue_of[m] = queue

    def _queue_room(self, i: int, queue: Queue, a: float) -> bool:
        """After this step at a (slowest noise) i's queue can still let each of its entrants in
        (`_lets_in`): the vehicles ahead of i in it as already decided this step, those behind it at the
        most the filter would let them (`_upper`)."""
        key = (i, a)
        if key not in self._room_memo:
            u, states, lines = self._u, [], self.lines
            for m in queue.members:
                acc = a if m == i else self._decided.get(m)
                states.append(self._one_step(m, self._upper(m) if acc is None else acc, -u))
            self._room_memo[key] = self._lets_in(queue.entrants, states, [lines[m] for m in queue.members],
                                                 self._step + 1, self._lead_track(queue.lead))
        return self._room_memo[key]

    def _queue_clear(self, i: int, tube: Tube) -> bool:
        """With i, the front of its queue, committed to `tube`, the rest of the queue can still let each of
        its entrants in, from where they are now."""
        queue = self._queue_of.get(i)
        if queue is None:
            return True
        rest = [m for m in queue.members if m != i]
        return self._lets_in_from_here(rest, queue.entrants, self._lead_track(i, tube))

    def _lets_in_from_here(self, members: list[int], entrants: list[int], lead) -> bool:
        """`_lets_in` of a queue of `members` where they are now."""
        obs = self._obs
        states = [(obs.route_pos[m], obs.speed[m]) for m in members]
        return self._lets_in(entrants, states, [self.lines[m] for m in members], self._step, lead)

    def _upper(self, m: int) -> float:
        """The most the filter lets free m accelerate this step: it can stop before its line and behind its
        leader (at least braking at the limit)."""
        if m not in self._uppers:
            lim, leader = self._b, self._leader_of.get(m)
            a = min(self._stop_bound(m, self.lines[m]), lim)
            if leader is not None and a >= -lim:
                a = self._leader_bound(m, leader, a)
            self._uppers[m] = _carried_out(self._obs.speed[m], max(a, -lim), self._dt, self._vmax)
        return self._uppers[m]

    def _lead_track(self, j: int | None, tube: Tube | None = None) -> tuple[int, list[float], list[float]] | None:
        """What the vehicle j ahead of a queue leaves it, from this step on: where j is at the least, less a
        spacing, and the least speed that position moves on at from then while j's rear is on the arm
        (inf once it is off) [m, m/s]. From a committed j's slow edge (or `tube`'s); a human, or a committed
        vehicle its tube has left, may stop where it can at the least, so it is held there. None: no j."""
        if j is None:
            return None
        if tube is None and j in self._tracks:
            return self._tracks[j]
        track_of = tube or self.tubes[j]
        if track_of is not None and self._step - track_of.start < len(track_of.lo):
            if track_of.track is None:
                track_of.track = self._track_of_tube(track_of, self.box_entry[j])
            track = track_of.track
        else:
            track = (self._step, [self._least_ends(j)[1] - self.spacing_m], [0.0])
        if tube is None:
            self._tracks[j] = track
        return track

    def _track_of_tube(self, tube: Tube, box_entry_m: float) -> tuple[int, list[float], list[float]]:
        """`_lead_track` of a tube's slow edge, for all its steps: the suffix least of its speed while the
        vehicle's rear is on the arm."""
        lo = tube.lo
        on_arm = int(np.searchsorted(lo - self.ctx.vehicle_length_m, box_entry_m, side="left"))
        wall = np.full(len(lo) + 1, math.inf)
        wall[:on_arm] = lo[:on_arm] - self.spacing_m
        speeds = np.append(np.diff(lo[:on_arm + 1]) / self.ctx.dt_s, math.inf)[:max(on_arm, 1)]
        least = np.full(len(wall), math.inf)
        least[:len(speeds)] = np.minimum.accumulate(speeds[::-1])[::-1]
        return tube.start, wall.tolist(), least.tolist()

    def _lets_in(self, entrants: list[int], states: list[tuple[float, float]], lines: list[float], t: int,
                 lead) -> bool:
        """Whether a queue at `states` (positions, speeds) at step t lets each of `entrants` in: its vehicles
        accelerating at the limit as far as each can while able to stop before its line and behind the
        one ahead (`_queue_step`), every entrant can, at its entry, stop a spacing behind where the last of
        them can stop (`_admits`), and then queues behind it. The first entrant of continuous flow, or one the
        env holds past its scenario time (`EnvConfig.hold_behind_humans`), enters once the last vehicle has
        passed the entry gate; one that never could just waits. Without noise one the env holds until it
        has room (`EpisodeContext.held_on_entry`, by a test at least as strict as `_admits`) needs none kept,
        nor do those after it. The witness ends as soon as the last entrant would be admitted: from then on
        the queue only moves away from it."""
        ctx, u = self.ctx, self._u
        s = [x[0] for x in states]
        nominal = [x[1] / (1.0 - u) for x in states]
        lines, pending = list(lines), list(entrants)
        for _ in range(100_000):
            if not pending:
                return True
            e = pending[0]
            if self.room_by_env[e]:
                return True
            if s and len(pending) == 1 and self._admits(s, nominal, e, lead, t):
                return True  # braking from here the queue already leaves the last room; going on only adds to it
            gated = ctx.continuous or self._step > self.entry_steps[e]  # the env holds it until the arm is clear
            due = (s[-1] if s else _track_at(lead, t)[0] + self.spacing_m) >= ctx.entry_gate_m if gated \
                else t >= self.entry_steps[e]
            if due:
                if not self._admits(s, nominal, e, lead, t):
                    return False
                pending.pop(0)
                if self.human[e]:
                    return True  # what comes in behind a human driver is its to answer
                s.append(ctx.entry_pos_m)
                nominal.append(self.entry_speeds[e])
                lines.append(self.lines[e])
                continue
            moved = self._queue_step(s, nominal, lines, lead, t)
            t += 1
            if not moved and (lead is None or t + 1 - lead[0] >= len(lead[1]) - 1):  # nothing more will move
                if gated:
                    return True
                t = max(t, self.entry_steps[e])
        return False

    def _queue_step(self, s: list[float], nominal: list[float], lines: list[float], lead, t: int) -> bool:
        """One step of `_lets_in`'s queue, in place: each vehicle accelerates at the limit, lowered so
        that at the fastest noise it can still stop before its line and behind where the one ahead can be
        at the least (the lead's track for the first); progress at the slowest noise. Whether any moved."""
        u, dt, vmax, far, gap = self._u, self._dt, self._vmax, self.far_room_m, self.spacing_m
        bd, up, down = self._b * dt, 1.0 + u, 1.0 - u
        a_s = a_v = None
        moved = False
        for k, pos in enumerate(s):
            was = nominal[k]
            want, room = min(was + bd, vmax), lines[k] - pos
            if room < far:
                want = self._within(want, room)
            if a_s is not None:  # behind the one ahead's braking future, from where it was
                first = a_s + max(a_v - bd, 0.0) * down * dt - gap
                want = min(want, max(first - pos, 0.0) / dt / up)
                room = a_s + self._stop_near(a_v) - gap - pos
                if room < far:
                    want = self._within(want, room)
            elif lead is not None:
                want = self._behind_track(want, pos, _track_at(lead, t + 1))
            a_s, a_v = pos, min(was * down, vmax)
            now = max(want, was - bd, 0.0)
            moved |= now > 0.0 or now != was
            nominal[k] = now
            s[k] = pos + min(now * down, vmax) * dt
        return moved

    def _within(self, want: float, room_m: float) -> float:
        """A nominal speed `want`, lowered where need be so that the fastest next speed stops within room_m."""
        u, dt, vmax = self._u, self._dt, self._vmax
        fast = min(want * (1.0 + u), vmax)
        if room_m < self.far_room_m and fast * dt + self._stop_far(fast) > room_m + 1e-9:
            want = min(want, max(self._max_speed_within(room_m), 0.0) / (1.0 + u))
        return want

    def _behind_track(self, want: float, pos: float, at: tuple[float, float]) -> float:
        """`want` lowered so that the next step stays behind a lead's track, and braking from there stops
        behind it as it moves on at its least speed (the stop of the speed in excess of that)."""
        wall, least = at
        if wall == math.inf:
            return want
        u, dt = self._u, self._dt
        want = min(want, max(wall - pos, 0.0) / dt / (1.0 + u))
        if want * (1.0 + u) > least:
            excess = self._within(want - least / (1.0 + u), wall - pos - least * dt)
            want = min(want, excess + least / (1.0 + u))
        return want

    def _admits(self, s: list[float], nominal: list[float], e: int, lead, t: int) -> bool:
        """Entrant e, entering at step t at its speed, can stop a spacing behind where the last of the
        queue can stop at the least (or, noise apart, by the spread of their difference, `_pair_clear`),
        and the last is a spacing beyond the entry; with no queue, behind the lead's track."""
        ctx, u = self.ctx, self._u
        entry, v_e = ctx.entry_pos_m, self.entry_speeds[e]
        if not s:
            wall, least = _track_at(lead, t) if lead is not None else (math.inf, 0.0)
            return wall == math.inf or (entry <= wall + 1e-9
                                        and entry + self._stop_far(max(v_e - least, 0.0)) <= wall + 1e-9)
        return self._brakes_behind(entry, v_e, s[-1], min(nominal[-1] * (1.0 - u), ctx.v_max_mps))

    def _assert_queues(self) -> None:
        """Test mode, without noise (where `_lets_in` is exact): every queue not already counted infeasible
        can let its entrants in from where it is. Not behind a human driver, who may brake to a stop
        anywhere (its hardest braking bounds it), which the vehicles entering behind it cannot answer."""
        if self.ctx.speed_noise > 0:
            return
        for queue in {id(q): q for q in self._queue_of.values()}.values():
            if any(m in self._was_flagged for m in queue.members) or queue.lead is not None and self.human[queue.lead]:
                continue
            if not self._lets_in_from_here(queue.members, queue.entrants, self._lead_track(queue.lead)):
                raise InvariantError(f"step {self._step}: the queue {queue.members} cannot let "
                                     f"{queue.entrants} in")

    # ---- a committed vehicle ---------------------------------------------------------------------------
    def _committed_accel(self, i: int, a_p: float) -> float:
        lim, tube = self._b, self.tubes[i]
        k = self._step + 1 - tube.start
        if k > tube.n_lo:  # its slow edge has left the route and it has not (noise beyond the sigmas)
            self._flag(i)
            return lim
        a_hi = self._fast_bound(i, tube, k) if tube.offered else math.inf  # else: full acceleration
        a_p = max(a_hi, -lim) if a_p > a_hi + 1e-9 else a_p  # an offered profile's fast edge is itself
        quick = self._keeps_tube_quick(i, a_p, tube, k)
        if quick:
            return a_p
        lo = tube.lo[k:]
        ok = lambda a: self._keeps_tube(i, np.asarray(a, dtype=float), tube, k, lo)
        if quick is None and ok([a_p])[0]:
            return a_p
        a_min = self._least_keeping(i, tube, k, lo)
        a_min = min(max(a_p, a_min), lim) if a_min <= lim + 1e-5 else a_min
        if a_min <= lim and self._keeps_tube_quick(i, a_min, tube, k):  # the bound settles it
            return a_min
        grid = np.linspace(a_p, lim, 33)
        good = ok(grid)
        if not good[-1]:
            self._flag(i)
            return max(min(lim, a_hi), -lim)
        j = int(good.argmax())
        fine = np.linspace(grid[j - 1], grid[j], 17)
        return float(fine[int(np.argmax(ok(fine)))])

    def _fast_bound(self, i: int, tube: Tube, k: int) -> float:
        """The largest acceleration that keeps i behind its fast edge next step (fastest noise); inf once
        the edge has left the route."""
        if k >= tube.hi_on:
            return math.inf
        obs, dt = self._obs, self._dt
        return ((tube.hi_list[k] - obs.route_pos[i]) / dt / (1.0 + self._u) - obs.speed[i]) / dt

    def _keeps_tube_quick(self, i: int, a: float, tube: Tube, k: int) -> bool | None:
        """`_keeps_tube` for one acceleration without arrays where a bound settles it (None: it does not).
        Beyond its slack the slow edge moves on no faster than full acceleration from `lo_speed`, so i,
        from a lower speed, falls behind it by at most the difference of the two lags behind v_max."""
        obs, u, dt, vmax = self._obs, self._u, self._dt, self._vmax
        s, w = obs.route_pos[i], obs.speed[i] + a * dt
        if k < tube.hi_on:  # the fast edge, while it is on the route
            fast = w * (1.0 + u)
            if s + (vmax if fast > vmax else (0.0 if fast < 0.0 else fast)) * dt > tube.hi_list[k] + 1e-6:
                return False
        if k >= tube.n_lo:
            return True
        lo0, v1 = tube.lo_list[k], w * (1.0 - u)
        v1 = vmax if v1 > vmax else (0.0 if v1 < 0.0 else v1)
        s1 = s + v1 * dt
        if s1 < lo0 - 1e-9:
            return False
        speeds = tube.lo_speed_list
        edge_speed = speeds[k] if k < tube.n_speeds else speeds[-1]
        if v1 >= edge_speed - 1e-9:
            return True
        lim = self._b
        lag = _lag_m(v1, lim, dt, vmax) - _lag_m(edge_speed, lim, dt, vmax)
        return True if s1 - lo0 >= (1.0 - u) * lag + 1e-9 else None

    def _least_keeping(self, i: int, tube: Tube, k: int, lo: np.ndarray) -> float:
        """The least acceleration `_keeps_tube_quick` accepts (its position and lag bounds both rise with
        the next speed; bisection on that speed)."""
        u, obs = self._u, self._obs
        dt, vmax, lim = self._dt, self._vmax, self._b
        s, v = obs.route_pos[i], obs.speed[i]
        if len(lo) == 0:
            return -lim
        edge, lo0 = tube.lo_speed_list[min(k, len(tube.lo_speed_list) - 1)], tube.lo_list[k]
        room = s - lo0 + (1.0 - u) * _lag_m(edge, lim, dt, vmax)
        low, high = 0.0, edge
        if room + high * dt - (1.0 - u) * _lag_m(high, lim, dt, vmax) < 1e-6:
            need = high
        else:
            for _ in range(30):
                mid = (low + high) / 2
                low, high = (low, mid) if room + mid * dt - (1.0 - u) * _lag_m(mid, lim, dt, vmax) >= 1e-6 else (mid, high)
            need = high
        need = max(need + 1e-7, (lo0 - s) / dt + 1e-7, 0.0)
        return (need / (1.0 - u) - v) / dt

    def _keeps_tube(self, i: int, a: np.ndarray, tube: Tube, k: int, lo: np.ndarray) -> np.ndarray:
        """For each candidate acceleration: after this step at it (slowest noise), full acceleration keeps
        i ahead of its slow edge `lo` (from the next step on); the fast edge holds by itself but for
        noise, checked for the next step."""
        ctx, u, obs = self.ctx, self.ctx.speed_noise, self._obs
        dt, vmax, lim = ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2
        v, s = obs.speed[i], obs.route_pos[i]
        fast = s + ((v + a * dt) * (1.0 + u)).clip(0.0, vmax) * dt
        edge = tube.hi[k] if k < tube.hi_on else np.inf  # beyond: gone
        ok = fast <= edge + 1e-6
        if len(lo) == 0:
            return ok  # the slow edge has left the route
        v1 = ((v + a * dt) * (1.0 - u)).clip(0.0, vmax)
        s1 = s + v1 * dt
        ok &= s1 >= lo[0] - 1e-9
        ahead = v1 >= tube.lo_speed[min(k, len(tube.lo_speed) - 1)] - 1e-9
        check = ok & ~ahead  # as far and as fast as the slow edge: full acceleration stays ahead of it
        if check.any() and len(lo) > 1:
            m = np.arange(1, len(lo))
            w = np.minimum(v1[check, None] + m * lim * dt, vmax) * (1.0 - u)
            mine = s1[check, None] + dt * w.cumsum(axis=1)
            ok[check] = (mine >= lo[None, 1:] - 1e-9).all(axis=1)
        return ok

    def _commit(self, i: int) -> bool:
        """Reserve i's tube of accelerating from where it is now; failing that (with offers, no noise), the
        earliest free of the slow profiles."""
        if self._take(i, self._accelerating_tube(i)):
            return True
        return self._offering() and self._offer(i)

    def _offering(self) -> bool:
        """Whether refused vehicles get profiles: offers on, and no noise (a profile is one trajectory)."""
        return self.cfg.offers and self.ctx.speed_noise == 0

    def _accelerating_tube(self, i: int) -> Tube:
        """From where i is now: full acceleration (noise at its bound) on the fast edge, and on the slow
        edge `commit_min_accel_mps2` until the box's tiles are cleared, then that speed after a pause."""
        ctx, u, route = self.ctx, self.ctx.speed_noise, self.ctx.routes[i]
        s, v, step = self._obs.route_pos[i], self._obs.speed[i], self._step
        a, dt, vmax = ctx.accel_limit_mps2, ctx.dt_s, ctx.v_max_mps
        end = route.length_m + 1e-6
        hi = np.concatenate(([s], go_positions(s, v, a, dt, vmax, u, end, compound=True)))
        slow, slow_speed = self._slow_edge(s, v, self.cover[i].last_s_m, end)
        slow = np.concatenate(([s] * self.slack_steps, slow))
        slow_speed = np.concatenate(([v] * self.slack_steps, slow_speed))
        brake = np.concatenate(([s], brake_positions(s, v, a, dt, 1.0 - u)))
        n = max(len(slow), len(brake))
        lo = np.maximum(padded(slow, n), padded(brake, n))
        lo_speed = np.maximum(padded(slow_speed, n), v)
        return Tube(step, hi, lo, lo_speed, route.length_m)

    def _slow_edge(self, s: float, v: float, clear_m: float, end_m: float) -> tuple[np.ndarray, np.ndarray]:
        """`slow_edge` from (s, v) to `end_m`; under noise lowered by `_noise_margin` (a position never
        goes back) and built far enough that the lowered edge, too, leaves the route: a tube that ended
        short of it would let the vehicle drive on unreserved while others take its lane."""
        ctx, u, c = self.ctx, self.ctx.speed_noise, self.cfg
        dt, pause = ctx.dt_s, int(round(c.exit_slack_s / ctx.dt_s))
        a = min(c.commit_min_accel_mps2, ctx.accel_limit_mps2)  # no faster than the fast edge
        if u <= 0:
            return slow_edge(s, v, a, dt, ctx.v_max_mps, u, clear_m, end_m, pause)
        # Built beyond end_m by a typical margin's cap, so that one build mostly suffices; the edge's
        # values do not depend on how far it is built, and it is cut at end_m.
        pos, speed = slow_edge(s, v, a, dt, ctx.v_max_mps, u, clear_m, end_m + _MARGIN_REACH_M, pause)
        margin, cap = self._noise_margin(pos, speed, clear_m)
        if pos[-1] - margin[-1] < end_m:
            pos, speed = slow_edge(s, v, a, dt, ctx.v_max_mps, u, clear_m, end_m + cap + 1.0, pause)
            margin, _ = self._noise_margin(pos, speed, clear_m)
        low = np.maximum.accumulate(pos - margin)
        last = int(low.searchsorted(end_m, side="left"))
        return low[:last + 1], speed[:last + 1]

    def _noise_margin(self, pos: np.ndarray, speed: np.ndarray, clear_m: float) -> tuple[np.ndarray, float]:
        """How far behind the slow edge (positions `pos`, nominal speeds `speed`) noise may leave a vehicle:
        `noise_sigmas` of the spread of its position, which grows while the edge accelerates through the
        box. Once the box is cleared the edge holds a speed that a vehicle commanding it keeps up with
        even at the noise's bound, so the margin stops growing: its value at the box's end plus the
        distance lost catching up, at the limit, `noise_sigmas` of the spread of the speed there. Also
        that cap [m]."""
        ctx, u, c = self.ctx, self.ctx.speed_noise, self.cfg
        spread = c.noise_sigmas * np.concatenate(([0.0], go_spread_m(speed[1:], ctx.dt_s, u)))
        k = min(int(pos.searchsorted(clear_m, side="left")), len(pos) - 1)
        lag_mps = c.noise_sigmas * u / math.sqrt(3.0) * math.sqrt(float(np.sum(speed[1:k + 1] ** 2)))
        cap = float(spread[k]) + lag_mps * lag_mps / (2.0 * ctx.accel_limit_mps2) + lag_mps * ctx.dt_s
        return np.minimum(spread, cap), cap

    def _offer(self, i: int) -> bool:
        """Reserve the first free of i's slow profiles in the order of their arrival at the line, each a
        tube of one trajectory; built a few at a time, so an early grant builds few."""
        ctx, route = self.ctx, self.ctx.routes[i]
        s, v = self._obs.route_pos[i], self._obs.speed[i]
        dt, vmax, lim = ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2
        hold, ramp_from = slow_choices(s, v, route.box_entry_m, self.offer_holds, self.offer_arrivals, dt, vmax, lim)
        for first in range(0, len(hold), _OFFER_CHUNK):
            rows = slice(first, first + _OFFER_CHUNK)
            speeds, pos = slow_profiles(s, v, hold[rows], ramp_from[rows], route.length_m, dt, vmax, lim)
            free = self._free_rows(i, pos)
            for w, p in zip(speeds[free], pos[free]):
                last = int(p.searchsorted(route.length_m, side="right")) + 1
                tube = self._profile_tube(i, p[:last], w[:last])
                if self._queue_clear(i, tube) and self._take(i, tube):
                    return True
        return False

    def _free_rows(self, i: int, pos: np.ndarray) -> np.ndarray:
        """For each profile (rows of positions from now, both edges the profile up to the box's exit):
        whether none of its cells (`_cells`) is held, for all rows at once through running counts of the
        held cells of i's tiles."""
        n = pos.shape[1]
        tiles, s_in, s_out = self._stretches(i, pos[0, 0])
        k_in = np.array([row.searchsorted(s_in, side="left") for row in pos]) - 1
        k_out = np.minimum(np.array([row.searchsorted(s_out, side="left") for row in pos]), n - 1)
        first, last = self._windows(self._step, k_in, k_out, tiles)
        free = self.table.free_windows(tiles, first, last)
        if self.humans:  # and out of each tile before a human driver may be in it
            free &= self.humans.before_block(i, self._earliest({}), tiles, last)
        return free

    def _profile_tube(self, i: int, pos: np.ndarray, speed: np.ndarray) -> Tube:
        """An offered profile as a tube: both edges the profile, except that once the box's tiles are
        cleared the slow edge pauses for `exit_slack_s` (freedom on the exit lane, no tile time)."""
        c = min(int(pos.searchsorted(self.cover[i].last_s_m, side="left")), len(pos) - 1)
        pause = int(round(self.cfg.exit_slack_s / self.ctx.dt_s))
        lo = np.concatenate((pos[:c + 1], np.full(pause, pos[c]), pos[c + 1:]))
        lo_speed = np.concatenate((speed[:c + 1], np.full(pause, speed[c]), speed[c + 1:]))
        return Tube(self._step, pos, lo, lo_speed, self.route_len[i], offered=True)

    def _take(self, i: int, tube: Tube) -> bool:
        """Reserve `tube` for i if it `_fits`."""
        fit = self._fits(i, tube)
        if fit is None:
            return False
        cells, held = fit
        self.tubes[i] = tube
        self.table.reserve(*cells, i)
        queue = self._queue_of.pop(i, None)
        if queue is not None:  # its queue now follows its tube
            queue.members.remove(i)
            queue.lead = i
            self._tracks.pop(i, None)
            self._room_memo.clear()
        if self.humans:
            self.humans.changed()  # the humans behind i now follow its tube
        self.held[i] = held
        self.release_at[i] = float(held[0][0]) if len(held[0]) else -math.inf
        return True

    def _fits(self, i: int, tube: Tube) -> tuple | None:
        """The cells of `tube` (`_cells`) if no tile of it is held then and it keeps its spacing to the
        committed vehicles i shares a lane with; else None."""
        cells, held = self._cells(i, tube)
        if not self.table.is_free(*cells):
            return None
        for j, other in enumerate(self.tubes):
            if other is not None and j != i and self._obs.status_codes[j] == DRIVING and not self._spaced(i, tube, j, other):
                return None
        if self.humans and not self._clear_of_humans(i, tube, cells):
            return None
        return cells, held

    def _cells(self, i: int, tube: Tube) -> tuple[tuple[np.ndarray, np.ndarray], list]:
        """(step, tile) cells of a tube: from the fast edge's entry to the slow edge's exit of each stretch,
        widened by its tile's time buffer."""
        tiles, s_in, s_out = self._stretches(i, tube.hi[0])
        k_in = tube.hi.searchsorted(s_in, side="left") - 1
        k_out = np.minimum(tube.lo.searchsorted(s_out, side="left"), len(tube.lo) - 1)
        first, last = self._windows(tube.start, k_in, k_out, tiles)
        counts = last - first + 1
        offsets = np.arange(counts.sum()) - (counts.cumsum() - counts).repeat(counts)
        cells = (first.repeat(counts) + offsets, tiles.repeat(counts))
        order = s_out.argsort(kind="stable")
        return cells, (s_out[order], tiles[order], first[order], last[order])

    def _stretches(self, i: int, from_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tile, entry and exit [m] of each stretch of i's coverage that ends beyond `from_m`."""
        cover = self.cover[i]
        live = cover.s_out_m >= from_m
        return cover.tiles[live], cover.s_in_m[live], cover.s_out_m[live]

    def _windows(self, start: int, k_in: np.ndarray, k_out: np.ndarray,
                 tiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First and last step held for each stretch: from the step before its entry (`k_in` steps after
        `start`) to its exit (`k_out`), widened by its tile's time buffer."""
        pad = self.buffer_steps[tiles]
        first = start + np.maximum(np.floor(k_in - pad), 0).astype(np.int64)
        last = start + np.ceil(k_out + pad).astype(np.int64)
        return first, last

    def _spaced(self, i: int, mine: Tube, j: int, theirs: Tube) -> bool:
        """Two tubes on a shared lane keep the spacing: on the arm (and the whole route when it is the
        same) j, already committed, is ahead; on a shared exit lane either may lead."""
        ctx, ri, rj = self.ctx, self.ctx.routes[i], self.ctx.routes[j]
        if ri.origin != rj.origin and ri.destination != rj.destination:
            return True  # no lane in common
        step = self._step
        n = max(mine.end, theirs.end) - step + 1
        hi_i, lo_i = mine.at(step, n, "hi"), mine.at(step, n, "lo")
        hi_j, lo_j = theirs.at(step, n, "hi"), theirs.at(step, n, "lo")
        both = ~np.isnan(hi_i) & ~np.isnan(lo_j)
        if ri.origin == rj.origin:
            on_arm = both if ri.route_id == rj.route_id else both & (lo_j - ctx.vehicle_length_m < rj.box_entry_m)
            if (hi_i[on_arm] > lo_j[on_arm] - self.spacing_m + 1e-9).any():
                return False
        if ri.destination == rj.destination and ri.origin != rj.origin:
            xi_hi, xi_lo, xj_hi, xj_lo = hi_i - ri.box_exit_m, lo_i - ri.box_exit_m, hi_j - rj.box_exit_m, lo_j - rj.box_exit_m
            near = both & ~np.isnan(hi_j) & ((xi_hi >= -ctx.vehicle_length_m) | (xj_hi >= -ctx.vehicle_length_m))
            i_behind = (xi_hi[near] <= xj_lo[near] - self.spacing_m + 1e-9).all()
            j_behind = (xj_hi[near] <= xi_lo[near] - self.spacing_m + 1e-9).all()
            return bool(i_behind or j_behind)
        return True

    def _release(self, obs: Observation, driving: list[int], step: int) -> None:
        """Give back the future cells of every stretch a committed vehicle has passed (or all of them
        once it has left)."""
        owner = self.table.owner
        for i, held in enumerate(self.held):
            if held is None:
                continue
            s_out, tiles, first, last = held
            pos = obs.route_pos[i] if obs.status_codes[i] == DRIVING else math.inf
            if pos <= self.release_at[i]:  # not past its next stretch yet
                continue
            done = int(s_out.searchsorted(pos, side="left"))
            for k in range(self.released[i], done):
                if last[k] > step:
                    col = owner[max(first[k], step + 1):last[k] + 1, tiles[k]]
                    col[col == i] = -1
            self.released[i] = done
            if done == len(s_out):
                self.held[i] = None
            else:
                self.release_at[i] = float(s_out[done])

    # ---- human drivers (`aim/humans.py`) ------------------------------------------------------------------
    def _gone_in(self, j: int) -> bool:
        """A human leader whose rear has entered the box: from there the tiles and `_clear_of_humans` keep
        the vehicle behind it out of its way, so that vehicle may ask for a tube."""
        return self.human[j] and self._obs.route_pos[j] - self.ctx.vehicle_length_m >= self.box_entry[j]

    def _earliest(self, tubes: dict[int, Tube]) -> Earliest:
        """Bounds on the commanded vehicles' progress (`commanded_earliest`): a committed one's fast edge
        (`tubes` stands in for some), a free one's line."""
        def track(j: int) -> tuple[int, np.ndarray] | None:
            tube = tubes.get(j, self.tubes[j])
            return None if tube is None else (tube.start, tube.hi)
        return commanded_earliest(self._step, track, self.lines.__getitem__)

    def _clear_of_humans(self, i: int, tube: Tube, cells: tuple[np.ndarray, np.ndarray]) -> bool:
        """i's tube keeps out of every human driver's way (`Humans.clear_of`)."""
        n, step = tube.end - self._step + 1, self._step

        def committed(j: int) -> tuple[np.ndarray, np.ndarray] | None:
            other = self.tubes[j] if j != i else None
            if other is None or other.end < step:
                return None
            m = other.end - step + 1
            return other.at(step, m, "hi"), other.at(step, m, "lo")
        return self.humans.clear_of(i, cells, self.table.owner, self._earliest({}), self._earliest({i: tube}),
                                    tube.at(step, n, "hi"), tube.at(step, n, "lo"), self.spacing_m, committed)

    # ---- the invariant, for tests ------------------------------------------------------------------------
    def _assert_invariant(self, obs: Observation, driving: list[int], step: int) -> None:
        ctx = self.ctx
        for i in driving:
            if i in self._flagged or self.human[i]:
                continue
            s, v, tube = obs.route_pos[i], obs.speed[i], self.tubes[i]
            if tube is not None:
                lo, hi = tube.at(step, 1, "lo")[0], tube.at(step, 1, "hi")[0]
                if np.isnan(lo):
                    raise InvariantError(f"step {step}: committed vehicle {i} at {s:.3f} m still on its route "
                                         f"after its tube has left it")
                if not lo - 1e-6 <= s <= hi + 1e-6:
                    raise InvariantError(f"step {step}: committed vehicle {i} at {s:.3f} m outside its tube "
                                         f"[{lo:.3f}, {hi:.3f}]")
            elif step > self.entry_steps[i] or not ctx.continuous:
                line = self.lines[i]
                if s + self._stop_far(v) > line + 1e-6:
                    raise InvariantError(f"step {step}: free vehicle {i} at {s:.3f} m, {v:.3f} m/s cannot stop "
                                         f"before {line:.3f} m")


def _carried_out(v: float, a: float, dt: float, v_max: float) -> float:
    """The acceleration a commanded speed carries out from speed v: v + a dt clipped to [0, v_max], so
    that a proposal beyond the speed limit and the limit itself count as the same command."""
    w = v + a * dt
    return a if 0.0 <= w <= v_max else ((v_max if w > 0 else 0.0) - v) / dt


def _track_at(track: tuple[int, list[float], list[float]], t: int) -> tuple[float, float]:
    """A lead's track (`Supervisor._lead_track`) at step t: its wall and least speed (the last after its end)."""
    start, wall, least = track
    k = min(max(t - start, 0), len(wall) - 1)
    return wall[k], least[k]


def _lag_m(v: float, a: float, dt: float, v_max: float) -> float:
    """How far accelerating at a from v falls behind driving at v_max from the next step on [m]."""
    n = int(math.ceil((v_max - v) / (a * dt) - 1e-9)) - 1
    return dt * (n * (v_max - v) - a * dt * n * (n + 1) / 2) if n > 0 else 0.0


def _max_speed_stopping_within(room_m: float, b: float, dt: float, scale: float) -> float:
    """The largest speed v1 with v1 dt + stop_distance_m(v1) <= room_m (-1 if room_m < 0). That distance
    rises with v1, continuous and linear for each number m of whole braking steps: find the m whose first
    speed m b dt still fits and solve its piece. Near a piece's end the tolerances of `_pieces_answer`
    decide, so it answers there."""
    if room_m < -1e-6:
        return -1.0
    room_m, bd = max(room_m, 0.0), b * dt
    half = scale * dt * bd / 2  # the distance at m b dt is m bd dt + half m (m - 1)
    lin = dt * bd - half
    m = int((-lin + math.sqrt(lin * lin + 4.0 * half * room_m)) / (2.0 * half))
    while m > 0 and m * bd * dt + half * m * (m - 1) > room_m:
        m -= 1
    while (m + 1) * bd * dt + half * (m + 1) * m <= room_m:
        m += 1
    if min((m + 1) * bd * dt + half * (m + 1) * m - room_m, room_m - m * bd * dt - half * m * (m - 1)) < 1e-6:
        return _pieces_answer(room_m, bd, dt, scale, range(max(0, m - 2), m + 3))
    v1 = (room_m + scale * dt * bd * m * (m + 1) / 2) / (dt + scale * dt * m)
    return min(v1, (m + 1) * bd)


def _pieces_answer(room_m: float, bd: float, dt: float, scale: float, pieces) -> float:
    """`_max_speed_stopping_within` from the candidate pieces: each one's solution where it lies in it."""
    best = 0.0
    for m in pieces:
        v1 = (room_m + scale * dt * bd * m * (m + 1) / 2) / (dt + scale * dt * m)
        if m <= v1 / bd + 1e-9 and (v1 / bd < m + 1 or m == 0 and v1 < bd):
            best = max(best, min(v1, (m + 1) * bd))
        elif v1 / bd >= m + 1:
            best = max(best, (m + 1) * bd - 1e-9)
    return best


def _smallest(ok, lo: float, hi: float, iters: int = 14) -> float | None:
    """The smallest a in [lo, hi] with ok(a) for ok monotone (true above a threshold); None if none."""
    if ok(lo):
        return lo
    if not ok(hi):
        return None
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


class SafetyFilter:
    """Any driving controller behind the supervisor: it proposes, the filter keeps the invariant."""

    drives = True

    def __init__(self, inner: Controller, cfg: FilterConfig = FilterConfig()) -> None:
        if not inner.drives:
            raise ConfigError(f"controller '{inner.name}' leaves the driving to SUMO: there is nothing to filter")
        self.inner = inner
        self.name = inner.name + FILTER_SUFFIX
        self.junction_type = inner.junction_type
        self.supervisor = Supervisor(cfg)

    @property
    def max_vehicles(self) -> int | None:
        return getattr(self.inner, "max_vehicles", None)

    def reset(self, context: EpisodeContext) -> None:
        self.inner.reset(context)
        self.supervisor.reset(context)

    def act(self, obs: Observation) -> np.ndarray:
        return self.supervisor.correct(obs, np.asarray(self.inner.act(obs), dtype=float))

    def episode_metrics(self) -> dict[str, float]:
        return self.supervisor.stats.metrics()


class FilteredBatch:
    """A batch policy (the Decision Transformer's) behind one supervisor per episode slot."""

    def __init__(self, inner, cfg: FilterConfig = FilterConfig()) -> None:
        self.inner, self.cfg = inner, cfg
        self.supervisors: dict[int, Supervisor] = {}

    def reset_slot(self, slot: int, context: EpisodeContext) -> None:
        self.inner.reset_slot(slot, context)
        if slot not in self.supervisors:
            self.supervisors[slot] = Supervisor(self.cfg)
        self.supervisors[slot].reset(context)

    def act_batch(self, slots: list[int], observations: list[Observation]) -> list[np.ndarray]:
        proposed = self.inner.act_batch(slots, observations)
        return [self.supervisors[s].correct(o, np.asarray(p, dtype=float))
                for s, o, p in zip(slots, observations, proposed)]

    def slot_metrics(self, slot: int) -> dict[str, float]:
        return self.supervisors[slot].stats.metrics()
