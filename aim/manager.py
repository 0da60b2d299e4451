"""First-come-first-served tile reservation (Dresner & Stone, JAIR 2008), as a controller.

A vehicle without a reservation asks the manager for one, proposing to cross by accelerating at the
limit up to v_max (or, failing that, by holding its speed through the box). The manager plays the
proposal forward step by step with the simulator's own integration, turns it into the time each
tile is touched (widened by a time buffer, longer on the grid's edge tiles), and accepts it if no
tile is held by another vehicle then and the plan keeps its distance to the reserved vehicles it
shares a lane with. With `offers` on (the default), a manager that cannot grant the proposal answers
with the earliest free arrival instead of a refusal, as Crossroads and RIM managers assign arrival
times: slow to a hold speed, hold it, and accelerate so as to reach the line at one of a few arrival
speeds, or else stop at the line and leave it at the earliest free time; the earliest arrival wins,
the faster one on a tie. An accepted vehicle follows its plan exactly; a refused one keeps able to
stop before the entry line, braking at most at the limit, and asks again after `retry_interval_s`.
So every vehicle either holds a reservation of the box or can stop before it: the manager's safety.
Human drivers get no plan; a plan is granted only if it keeps out of their way (`aim/humans.py`).
`fcfs` is the paper's manager (two proposals, a refusal, a retry every 0.5 s), controller `aim-fcfs`.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from aim.humans import Earliest, Humans, commanded_earliest
from aim.schedule import accel_times_s
from aim.tiles import RouteCoverage, network_coverage
from sumo_bridge.errors import ConfigError
from sumo_bridge.types import DRIVING, WAITING, EpisodeContext, Observation


@dataclass(frozen=True)
class AimConfig:
    """AIM parameters; tile and buffer defaults are the AIM4 simulator's."""

    tile_m: float = 1.0
    """Side of a square tile [m]."""
    static_buffer_m: float = 0.25
    """Margin added around the footprint on every side before mapping it to tiles [m]."""
    time_buffer_inner_s: float = 0.1
    """A tile is held this long before and after it is touched [s]."""
    time_buffer_edge_s: float = 0.25
    """The same for tiles on the edge of the grid, where vehicles enter and leave [s]."""
    retry_interval_s: float = 0.1
    """A refused vehicle asks again after this long [s] (the paper's manager: 0.5)."""
    stop_margin_m: float = 0.5
    """A vehicle without a reservation stops this far before the entry line [m]."""
    follow_gap_m: float = 1.0
    """Least bumper-to-bumper gap to a vehicle ahead on the same lane [m]."""
    sample_m: float = 0.05
    """Spacing of the footprint samples that map a route to tiles [m]."""
    approach_decel_mps2: float = 0.0
    """Deceleration a vehicle without a reservation plans its stop before the entry line with; 0: the
    acceleration limit (AIM's: full speed until braking at the limit is needed). Lower starts braking
    earlier and more gently, so a vehicle that brakes late can still stop (margin for an imitator)."""

    offers: bool = True
    """A request that cannot be granted as proposed is answered with the earliest free arrival among
    the offer profiles below, instead of a refusal (the paper's manager: False)."""
    offer_speed_step_mps: float = 0.5
    """Spacing of the hold speeds an offer may slow to, from this up to v_max [m/s]."""
    arrival_speed_fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)
    """Speeds, as fractions of v_max, at which an offer reaches the entry line after its hold."""
    offer_horizon_s: float = 60.0
    """Latest time after stopping at the line at which a stop-and-go offer may leave it [s]."""
    human_accel_mps2: float = 1.5
    """The most a human driver accelerates, as the manager assumes (the suite's SUMO drivers' accel)."""
    human_decel_mps2: float = 4.5
    """The hardest a human driver brakes, as the manager assumes (their emergency decel)."""

    def __post_init__(self) -> None:
        if not self.arrival_speed_fractions or any(not 0 < f <= 1 for f in self.arrival_speed_fractions):
            raise ConfigError(f"aim.arrival_speed_fractions must be a non-empty list of values in (0, 1], "
                              f"got {list(self.arrival_speed_fractions)}")
        for name in ("tile_m", "retry_interval_s", "sample_m", "offer_speed_step_mps", "offer_horizon_s",
                     "human_accel_mps2", "human_decel_mps2"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"aim.{name} must be > 0, got {getattr(self, name)}")
        for name in ("static_buffer_m", "time_buffer_inner_s", "time_buffer_edge_s", "stop_margin_m",
                     "follow_gap_m", "approach_decel_mps2"):
            if getattr(self, name) < 0:
                raise ConfigError(f"aim.{name} must be >= 0, got {getattr(self, name)}")

    def fcfs(self) -> AimConfig:
        """The paper's manager with these buffers: proposals only, refusals, a retry every 0.5 s."""
        return replace(self, offers=False, retry_interval_s=0.5)


_OFFER_CHUNK = 8
"""Slow profiles built per numpy call while a request looks for its earliest free arrival."""
_STOP_TRIES = 8
"""Free start times a stop-and-go offer tries against the lanes' spacing before the request is refused."""


class Plan:
    """A reserved trajectory: speed and route position at steps `start_step`, `start_step` + 1, ..."""

    __slots__ = ("start_step", "speed_mps", "pos_m", "speed_list", "end_step")

    def __init__(self, start_step: int, speed_mps: np.ndarray, pos_m: np.ndarray) -> None:
        self.start_step = start_step
        self.speed_mps = speed_mps
        self.pos_m = pos_m
        self.speed_list: list[float] = speed_mps.tolist()
        """The speeds as a list, for per-step lookups without numpy scalar overhead."""
        self.end_step = start_step + len(pos_m) - 1


def play_forward(pos_m: float, speed_mps: float, hold_until_m: float, route_length_m: float, dt_s: float,
                 v_max_mps: float, accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and positions, from now until the route is left, of a vehicle that holds its speed until
    its front passes `hold_until_m` and then accelerates at `accel_mps2` up to v_max.

    Same integration as the simulator: v' = min(v + a dt, v_max), s' = s + v' dt.
    """
    hold_steps = 0
    if hold_until_m > pos_m:
        if speed_mps <= 0:
            raise ValueError("a stopped vehicle cannot hold its speed across the box")
        hold_steps = int(math.ceil((hold_until_m - pos_m) / (speed_mps * dt_s)))
    ramp = max(0.0, route_length_m - pos_m - hold_steps * speed_mps * dt_s)
    n = hold_steps + int((ramp / max(speed_mps, accel_mps2 * dt_s) + 2 * v_max_mps / accel_mps2) / dt_s) + 2
    k = np.arange(1, n + 1)
    v = np.where(k <= hold_steps, speed_mps, np.minimum(speed_mps + (k - hold_steps) * accel_mps2 * dt_s, v_max_mps))
    s = pos_m + v.cumsum() * dt_s
    last = int(s.searchsorted(route_length_m, side="right")) + 1  # the step that leaves the route
    return np.concatenate(([speed_mps], v[:last])), np.concatenate(([pos_m], s[:last]))


def slow_profiles(pos_m: float, speed_mps: float, hold_mps: np.ndarray, ramp_from_m: np.ndarray,
                  route_length_m: float, dt_s: float, v_max_mps: float,
                  accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and positions (profiles x steps, step 0 now) of vehicles that change speed toward
    `hold_mps[c]` at the limit, hold it until the front passes `ramp_from_m[c]`, then accelerate at
    the limit up to v_max; rows run at least until each leaves the route. Same integration as the
    simulator, so a row followed step by step is driven exactly."""
    step = accel_mps2 * dt_s
    change = np.abs(hold_mps - speed_mps)
    sign = np.sign(hold_mps - speed_mps)
    n1 = np.ceil(change / step - 1e-9).astype(np.int64)
    moved = np.where(n1 > 0, n1 * speed_mps + sign * (step * n1 * (n1 - 1) / 2 + change), 0.0) * dt_s
    n2 = np.maximum(0, np.ceil((ramp_from_m - pos_m - moved) / (hold_mps * dt_s) - 1e-9)).astype(np.int64)
    ramp_at = n1 + n2
    left_m = np.maximum(0.0, route_length_m - pos_m - moved - n2 * hold_mps * dt_s)
    ramp_s = accel_times_s(hold_mps, left_m, accel_mps2, v_max_mps)
    n = int((ramp_at + np.ceil(ramp_s / dt_s)).max()) + 3
    k = np.arange(1, n + 1)[None, :]
    v = np.where(k <= ramp_at[:, None], speed_mps + sign[:, None] * np.minimum(k * step, change[:, None]),
                 np.minimum(hold_mps[:, None] + (k - ramp_at[:, None]) * step, v_max_mps))
    v = np.concatenate([np.full((len(hold_mps), 1), speed_mps), v], axis=1)
    s = pos_m + np.concatenate([np.zeros((len(hold_mps), 1)), v[:, 1:].cumsum(axis=1) * dt_s], axis=1)
    return v, s


def offer_grid(v_max_mps: float, speed_step_mps: float,
               arrival_fractions: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The hold speed and arrival speed of each slow profile an offer may choose: every hold speed of the
    grid (`speed_step_mps` up to v_max) with each arrival speed above it. Read-only arrays, made once per
    setting (every episode asks)."""
    return _offer_grid(v_max_mps, speed_step_mps, tuple(arrival_fractions))


@functools.lru_cache(maxsize=16)
def _offer_grid(v_max_mps: float, speed_step_mps: float,
                arrival_fractions: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    w, u = np.meshgrid(np.arange(speed_step_mps, v_max_mps, speed_step_mps),
                       v_max_mps * np.asarray(arrival_fractions))
    holds, arrivals = w[u > w], u[u > w]
    holds.flags.writeable = arrivals.flags.writeable = False
    return holds, arrivals


def slow_choices(pos_m: float, speed_mps: float, line_m: float, holds_mps: np.ndarray, arrivals_mps: np.ndarray,
                 dt_s: float, v_max_mps: float, accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold speeds and ramp starts of the slow profiles of `offer_grid` from (pos, speed), ordered by their
    arrival at `line_m`, the faster arrival first on a tie (to the step, from the continuous-time
    profile); one per arrival step."""
    w, u, a = holds_mps, arrivals_mps, accel_mps2
    ramp_from = line_m - (u * u - w * w) / (2 * a)
    changed_at = pos_m + np.abs(speed_mps * speed_mps - w * w) / (2 * a)
    ramp_at = np.maximum(changed_at, ramp_from)
    t = (np.abs(speed_mps - w) / a + np.maximum(0.0, ramp_from - changed_at) / w
         + accel_times_s(w, np.maximum(0.0, line_m - ramp_at), a, v_max_mps))
    arrive = np.floor(t / dt_s)
    order = np.lexsort((-u, arrive))
    order = order[np.concatenate(([True], np.diff(arrive[order]) > 0))]
    return w[order], ramp_from[order]


def stop_and_go(pos_m: float, speed_mps: float, stop_at_m: float, route_length_m: float, dt_s: float,
                v_max_mps: float, accel_mps2: float) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Speeds and positions of a vehicle that holds its speed, brakes at the limit to stand still at or
    before `stop_at_m` (a stopped one stays where it is), and accelerates at the limit from the next
    step on, until it leaves the route; with the index of its last standing step. None if it cannot
    stop there any more."""
    step = accel_mps2 * dt_s
    brake = speed_mps - step * np.arange(1, int(math.ceil(speed_mps / step - 1e-9)) + 1)
    brake[-1:] = 0.0  # the last braking step stands still
    room = stop_at_m - pos_m - brake.sum() * dt_s
    if room < -1e-9 and speed_mps > 0:
        return None
    # Slower than one braking step it has all but stopped (held at such a crawl it would take for ever to
    # reach the point): it stands where it is at once.
    cruise = int(room // (speed_mps * dt_s)) if speed_mps >= step else 0
    k = np.arange(1, int((math.sqrt(2 * max(route_length_m - pos_m, 0.0) / accel_mps2) + v_max_mps / accel_mps2)
                          / dt_s) + 3)
    v = np.concatenate(([speed_mps], np.full(cruise, speed_mps), brake, np.minimum(k * step, v_max_mps)))
    s = pos_m + np.concatenate(([0.0], v[1:].cumsum() * dt_s))
    last = int(s.searchsorted(route_length_m, side="right")) + 1
    return v[:last], s[:last], cruise + brake.size


class ReservationTable:
    """Owner of every tile at every step of the episode (-1: free). It starts with room for a short
    episode and grows when a reservation reaches beyond that, so that a table sized for the longest
    episode is not filled anew for every episode."""

    def __init__(self, n_tiles: int, steps: int = 512) -> None:
        self.owner = np.full((steps, n_tiles), -1, dtype=np.int16)

    def ensure(self, last_step: int) -> None:
        """Grow the table to hold steps up to `last_step`."""
        if last_step >= self.owner.shape[0]:
            more = np.full((max(last_step + 1, 2 * self.owner.shape[0]) - self.owner.shape[0], self.owner.shape[1]),
                           -1, dtype=np.int16)
            self.owner = np.vstack([self.owner, more])

    def is_free(self, steps: np.ndarray, tiles: np.ndarray) -> bool:
        self.ensure(int(steps.max(initial=0)))
        return bool((self.owner[steps, tiles] < 0).all())

    def free_windows(self, tiles: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
        """For rows of per-tile windows (R, T) of steps first .. last: whether no cell of the row is held,
        for all rows at once through running counts of the held cells of each tile."""
        base, top = int(first.min()), int(last.max())
        self.ensure(top)
        held = np.concatenate((np.zeros((1, len(tiles)), dtype=np.int64),
                               np.cumsum(self.owner[base:top + 1, tiles] >= 0, axis=0)))
        cols = np.arange(len(tiles))
        return (held[last - base + 1, cols] == held[first - base, cols]).all(axis=1)

    def free_shifts(self, steps: np.ndarray, tiles: np.ndarray, shifts: np.ndarray) -> np.ndarray:
        """Which of `shifts` leave every cell (step + shift, tile) free."""
        self.ensure(int(steps.max(initial=0) + shifts.max(initial=0)))
        return (self.owner[steps[None, :] + shifts[:, None], tiles[None, :]] < 0).all(axis=1)

    def reserve(self, steps: np.ndarray, tiles: np.ndarray, vehicle: int) -> None:
        self.ensure(int(steps.max(initial=0)))
        self.owner[steps, tiles] = vehicle


def cell_windows(plan: Plan, cover: RouteCoverage, buffer_steps: np.ndarray) -> tuple[np.ndarray, ...]:
    """The tiles a plan still crosses, and per tile the first and last step it holds it: the stretch's
    entry and exit time, widened by the tile's buffer."""
    tiles, first, last = plans_windows([plan], cover, buffer_steps)
    return tiles, first[0], last[0]


def plans_windows(plans: list[Plan], cover: RouteCoverage, buffer_steps: np.ndarray) -> tuple[np.ndarray, ...]:
    """`cell_windows` of plans from the same state (the same start and position, so the same tiles): the
    tiles (T,), and first and last steps (R, T), one row per plan."""
    live = cover.s_out_m >= plans[0].pos_m[0]
    tiles = cover.tiles[live]
    n = len(tiles)
    edges = np.concatenate((cover.s_in_m[live], cover.s_out_m[live]))
    k = np.array([np.interp(edges, p.pos_m, np.arange(len(p.pos_m), dtype=float)) for p in plans])  # (R, 2T)
    pad = buffer_steps[tiles]
    first = plans[0].start_step + np.maximum(np.floor(k[:, :n] - pad), 0).astype(np.int64)
    last = plans[0].start_step + np.ceil(k[:, n:] + pad).astype(np.int64)
    return tiles, first, last


def tile_cells(plan: Plan, cover: RouteCoverage, buffer_steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (step, tile) cells a plan holds (`cell_windows`), one per step and tile."""
    tiles, first, last = cell_windows(plan, cover, buffer_steps)
    counts = last - first + 1
    offsets = np.arange(counts.sum()) - (counts.cumsum() - counts).repeat(counts)
    return first.repeat(counts) + offsets, tiles.repeat(counts)


def keeps_distance(mine: Plan, theirs: Plan, my_offset_m: float, their_offset_m: float, near_m: float,
                   spacing_m: float) -> bool:
    """Whether two plans on a shared lane stay `spacing_m` apart (front to front) at every common step
    at which both fronts are beyond `near_m` in the lane's coordinate (route position minus offset)."""
    lo, hi = max(mine.start_step, theirs.start_step), min(mine.end_step, theirs.end_step)
    if lo > hi:
        return True
    a = mine.pos_m[lo - mine.start_step:hi - mine.start_step + 1] - my_offset_m
    b = theirs.pos_m[lo - theirs.start_step:hi - theirs.start_step + 1] - their_offset_m
    both = (a >= near_m) & (b >= near_m)
    return bool((np.abs(a[both] - b[both]) >= spacing_m).all())


class AimController:
    """FCFS tile reservation; see the module docstring."""

    name = "aim"
    drives = True
    junction_type = "priority"
    reference = True
    config_section = "aim"

    def __init__(self, cfg: AimConfig = AimConfig()) -> None:
        self.cfg = cfg

    # ---- set-up ------------------------------------------------------------------------------------
    def reset(self, context: EpisodeContext) -> None:
        self.ctx = context
        c = self.cfg
        self.grid, coverage = network_coverage(context.scenario.network, list(context.network_routes), c.tile_m,
                                               context.vehicle_length_m, context.vehicle_width_m,
                                               c.static_buffer_m, c.sample_m)
        self.cover = [coverage[(r.origin, r.destination)] for r in context.routes]
        dt = context.dt_s
        edge = self.grid.is_edge()
        self.buffer_steps = np.where(edge, self.cfg.time_buffer_edge_s, self.cfg.time_buffer_inner_s) / dt
        self.table = ReservationTable(self.grid.n_tiles)
        n = len(context.routes)
        self.plans: list[Plan | None] = [None] * n
        # A vehicle first asks on entering (its entry step); after a refusal, `retry_interval_s` later.
        self.next_request = [int(round(v.entry_time_s / dt)) for v in context.scenario.vehicles]
        self.retry_steps = max(1, int(round(self.cfg.retry_interval_s / dt)))
        self._offer_holds, self._offer_arrivals = offer_grid(context.v_max_mps, c.offer_speed_step_mps,
                                                             c.arrival_speed_fractions)
        self._next_ask_step = 0
        self.humans = Humans(context, self.cover, self.buffer_steps, self.grid.n_tiles, c.human_accel_mps2,
                             c.human_decel_mps2)
        """The human drivers: never planned for, kept out of the way of (`_clear_of_humans`)."""
        self._human = self.humans.flags if self.humans else None
        """Per vehicle, human-driven; None without human drivers (the per-step loop's test)."""

    # ---- each step ---------------------------------------------------------------------------------
    def act(self, obs: Observation) -> np.ndarray:
        ctx = self.ctx
        dt, lim, vmax = ctx.dt_s, ctx.accel_limit_mps2, ctx.v_max_mps
        step = int(round(obs.time_s / dt))
        status, plans = obs.status_codes, self.plans
        driving = [i for i, st in enumerate(status) if st == DRIVING]
        self._obs, self._driving = obs, driving
        human = self._human
        if human:
            self.humans.begin(obs, step)
            self._next_ask_step = step  # a human's move can free the box at any step
        if step >= self._next_ask_step:
            for i in self._askers(obs, driving, step):
                self._request(i, obs, step)
            waiting = [self.next_request[i] for i, p in enumerate(plans) if p is None]
            self._next_ask_step = max(step + 1, min(waiting, default=1 << 62))
        accel, speed = [0.0] * len(plans), obs.speed
        for i in driving:
            if human and human[i]:
                continue
            plan = plans[i]
            if plan is not None:
                k = step - plan.start_step + 1
                speeds = plan.speed_list
                a = ((speeds[k] if k < len(speeds) else vmax) - speed[i]) / dt
            else:
                a = self._approach(i, obs, driving)
            accel[i] = lim if a > lim else (-lim if a < -lim else a)
        return np.array(accel)

    def _askers(self, obs: Observation, driving: list[int], step: int) -> list[int]:
        """Vehicles due to ask, nearest to the box first: on each arm only the front-most one without a
        reservation may ask, so nobody reserves a path through a queued vehicle."""
        routes = self.ctx.routes
        front_unreserved: dict[str, int] = {}
        for i in sorted(driving, key=lambda i: -obs.route_pos[i]):
            arm = routes[i].origin
            if self.plans[i] is None and arm not in front_unreserved and not self.humans.flags[i]:
                front_unreserved[arm] = i
        due = [i for i in front_unreserved.values() if step >= self.next_request[i]]
        return sorted(due, key=lambda i: routes[i].box_entry_m - obs.route_pos[i])

    def _request(self, i: int, obs: Observation, step: int) -> None:
        granted = self._offer(i, obs, step) if self.cfg.offers else self._propose(i, obs, step)
        if granted is None:
            self.next_request[i] = step + self.retry_steps
            return
        plan, (steps, tiles) = granted
        self.table.reserve(steps, tiles, i)
        self.plans[i] = plan
        if self.humans:
            self.humans.changed()  # the humans behind i now follow its plan

    def _granted(self, i: int, plan: Plan) -> tuple[Plan, tuple[np.ndarray, np.ndarray]] | None:
        cells = tile_cells(plan, self.cover[i], self.buffer_steps)
        ok = (self.table.is_free(*cells) and self._spaced(i, plan)
              and (not self.cfg.offers or self._clear_behind(i, plan))
              and (not self.humans or self._clear_of_humans(i, plan, cells)))
        return (plan, cells) if ok else None

    def _earliest(self, plans: dict[int, Plan]) -> Earliest:
        """Bounds on the commanded vehicles' progress (`commanded_earliest`): each one's plan (`plans`
        stands in for some), or, without one, its stopping point."""
        def track(j: int) -> tuple[int, np.ndarray] | None:
            plan = plans.get(j, self.plans[j])
            return None if plan is None else (plan.start_step, plan.pos_m)
        return commanded_earliest(self.humans.step, track,
                                  lambda j: self.ctx.routes[j].box_entry_m - self.cfg.stop_margin_m)

    def _clear_of_humans(self, i: int, plan: Plan, cells: tuple[np.ndarray, np.ndarray]) -> bool:
        """The plan keeps out of every human driver's way (`Humans.clear_of`)."""
        step = self.humans.step
        pos = plan.pos_m[step - plan.start_step:]

        def committed(j: int) -> tuple[np.ndarray, np.ndarray] | None:
            other = self.plans[j] if j != i else None
            if other is None or step - other.start_step >= len(other.pos_m):
                return None
            rest = other.pos_m[step - other.start_step:]
            return rest, rest
        return self.humans.clear_of(i, cells, self.table.owner, self._earliest({}), self._earliest({i: plan}), pos,
                                    pos, self.ctx.vehicle_length_m + self.cfg.follow_gap_m, committed)

    def _clear_behind(self, i: int, plan: Plan) -> bool:
        """An offer slower than accelerating leaves room for whoever comes behind on the arm: every driving
        vehicle behind it, and the next one still to enter (at its scenario time, or in continuous flow
        once this one has passed the entry gate), can stop behind it braking at the limit from now or
        from its entry. (An asker is the front-most vehicle of its arm without a reservation, so all
        behind it have none.)"""
        ctx, obs, step = self.ctx, self._obs, plan.start_step
        arm = ctx.routes[i].origin
        behind = [(obs.route_pos[j], obs.speed[j], 0) for j in self._driving
                  if ctx.routes[j].origin == arm and obs.route_pos[j] < obs.route_pos[i]]
        if not behind and not ctx.entry_closed(obs.time_s):
            waiting = [j for j, st in enumerate(obs.status_codes) if st == WAITING and ctx.routes[j].origin == arm]
            if waiting:
                e = min(waiting, key=lambda j: ctx.scenario.vehicles[j].entry_time_s)
                delay = (int(np.argmax(plan.pos_m >= ctx.entry_gate_m)) if ctx.continuous
                         else int(round(ctx.scenario.vehicles[e].entry_time_s / ctx.dt_s)) - step)
                behind.append((ctx.entry_pos_m, ctx.scenario.vehicles[e].entry_speed_mps, max(delay, 0)))
        spacing, b = ctx.vehicle_length_m + self.cfg.follow_gap_m, ctx.accel_limit_mps2
        for pos, speed, delay in behind:
            t = np.arange(len(plan.pos_m) - delay) * ctx.dt_s
            reach = pos + np.where(t < speed / b, speed * t - b * t * t / 2, speed * speed / (2 * b))
            if (plan.pos_m[delay:] - spacing < reach - 1e-9).any():
                return False
        return True

    def _propose(self, i: int, obs: Observation, step: int) -> tuple[Plan, tuple] | None:
        """The paper's request: accelerate from now, or else hold the speed through the box."""
        route, ctx = self.ctx.routes[i], self.ctx
        pos, speed = obs.route_pos[i], obs.speed[i]
        proposals = [pos]  # accelerate from now
        if speed > 1.0:
            proposals.append(route.box_exit_m + ctx.vehicle_length_m)  # hold the speed through the box
        for hold_until in proposals:
            v, s = play_forward(pos, speed, hold_until, route.length_m, ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2)
            granted = self._granted(i, Plan(step, v, s))
            if granted is not None:
                return granted
        return None

    def _offer(self, i: int, obs: Observation, step: int) -> tuple[Plan, tuple] | None:
        """The earliest free arrival: accelerating from now, else the slow profiles by arrival time (the
        faster arrival on a tie), else stopping at the line and leaving it at the earliest free time.
        Profiles are built a few at a time in the order of their arrival, so a request granted early
        builds few."""
        route, ctx = self.ctx.routes[i], self.ctx
        pos, speed = obs.route_pos[i], obs.speed[i]
        v, s = play_forward(pos, speed, pos, route.length_m, ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2)
        fastest = Plan(step, v, s)
        granted = self._granted(i, fastest)
        if granted is not None or pos >= route.box_entry_m:
            return granted
        tiles, _, last = cell_windows(fastest, self.cover[i], self.buffer_steps)
        if self.humans and not self.humans.before_block(i, self._earliest({}), tiles, last):
            return None  # a human may be in a tile before even the fastest plan has left it, so before any
        hold, ramp_from = slow_choices(pos, speed, route.box_entry_m, self._offer_holds, self._offer_arrivals,
                                       ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2)
        for first in range(0, len(hold), _OFFER_CHUNK):
            rows = slice(first, first + _OFFER_CHUNK)
            v, s = slow_profiles(pos, speed, hold[rows], ramp_from[rows], route.length_m, ctx.dt_s, ctx.v_max_mps,
                                 ctx.accel_limit_mps2)
            plans = [Plan(step, v[row, :last], s[row, :last]) for row in range(len(v))
                     for last in [int(s[row].searchsorted(route.length_m, side="right")) + 1]]
            for row in np.flatnonzero(self._free_plans(i, plans)):
                granted = self._granted(i, plans[row])
                if granted is not None:
                    return granted
        return self._stop_and_go(i, pos, speed, step)

    def _free_plans(self, i: int, plans: list[Plan]) -> np.ndarray:
        """Which plans (all from i's state now) hold no reserved cell and none a human driver may reach
        first: the first tests of `_granted`, for several plans at once."""
        tiles, first, last = plans_windows(plans, self.cover[i], self.buffer_steps)
        if not len(tiles):
            return np.ones(len(plans), dtype=bool)
        free = self.table.free_windows(tiles, first, last)
        if self.humans:
            free &= self.humans.before_block(i, self._earliest({}), tiles, last)
        return free

    def _stop_and_go(self, i: int, pos: float, speed: float, step: int) -> tuple[Plan, tuple] | None:
        """Stop before the line and leave it at the earliest time whose cells are free and that keeps
        the spacing. Leaving from rest is the same plan whenever it starts, so its cells are one set
        shifted in time; a vehicle that would stand on a tile gets no such offer."""
        route, ctx, c = self.ctx.routes[i], self.ctx, self.cfg
        found = stop_and_go(pos, speed, route.box_entry_m - c.stop_margin_m, route.length_m, ctx.dt_s,
                            ctx.v_max_mps, ctx.accel_limit_mps2)
        if found is None or found[1][found[2]] >= self.cover[i].first_s_m:
            return None
        v, s, stand = found
        steps, tiles = tile_cells(Plan(step, v, s), self.cover[i], self.buffer_steps)
        horizon = int(round(c.offer_horizon_s / ctx.dt_s))
        tries = _STOP_TRIES
        for first in range(0, horizon + 1, 64):
            shifts = np.arange(first, min(first + 64, horizon + 1))
            for wait in shifts[self.table.free_shifts(steps, tiles, shifts)].tolist():
                plan = Plan(step, np.insert(v, stand + 1, np.zeros(wait)),
                            np.insert(s, stand + 1, np.full(wait, s[stand])))
                cells = (steps + wait, tiles)
                if (self._spaced(i, plan) and self._clear_behind(i, plan)
                        and (not self.humans or self._clear_of_humans(i, plan, cells))):
                    return plan, cells
                tries -= 1
                if not tries:  # the lanes, not the box, hold it back: ask again next time
                    return None
        return None

    def _spaced(self, i: int, plan: Plan) -> bool:
        """The plan keeps its distance to every reserved plan that shares its approach or exit lane."""
        ctx, routes = self.ctx, self.ctx.routes
        spacing = ctx.vehicle_length_m + self.cfg.follow_gap_m
        mine = routes[i]
        for j, other in enumerate(self.plans):
            if other is None or j == i:
                continue
            theirs = routes[j]
            if theirs.origin == mine.origin and not keeps_distance(
                    plan, other, 0.0, 0.0, -math.inf, spacing):
                return False
            if theirs.destination == mine.destination and not keeps_distance(
                    plan, other, mine.box_exit_m, theirs.box_exit_m, -ctx.vehicle_length_m, spacing):
                return False
        return True

    def _approach(self, i: int, obs: Observation, driving: list[int]) -> float:
        """Acceleration of a vehicle without a reservation: as fast as allowed while it can still stop
        before the entry line and behind the vehicle ahead on its arm, braking at `approach_decel_mps2`."""
        ctx, route = self.ctx, self.ctx.routes[i]
        room = route.box_entry_m - self.cfg.stop_margin_m - obs.route_pos[i]
        for j in driving:
            if j != i and ctx.routes[j].origin == route.origin and obs.route_pos[j] > obs.route_pos[i]:
                room = min(room, obs.route_pos[j] - ctx.vehicle_length_m - self.cfg.follow_gap_m - obs.route_pos[i])
        b, dt = min(self.cfg.approach_decel_mps2 or ctx.accel_limit_mps2, ctx.accel_limit_mps2), ctx.dt_s
        # Fastest next speed v' from which braking at b still stops within the room left after this step.
        v_safe = max(0.0, -b * dt / 2 + math.sqrt((b * dt / 2) ** 2 + 2 * b * max(room, 0.0)) - b * dt)
        return (min(v_safe, ctx.v_max_mps) - obs.speed[i]) / dt


class AimFcfsController(AimController):
    """The paper's manager (`AimConfig.fcfs`): the vehicle's two proposals, or a refusal and a retry
    every 0.5 s; the buffers and the rest of the configuration as given."""

    name = "aim-fcfs"

    def __init__(self, cfg: AimConfig = AimConfig()) -> None:
        super().__init__(cfg.fcfs())


class AimReplanController(AimController):
    """AIM whose reservations are rebuilt from the current state at every step, so that what it does
    is a function of the state alone (no grant or refusal remembered from an earlier step; a plan is
    reused only where recomputing it from the state would give it again, see `_accelerate`).

    Each step: every vehicle that can no longer stop before the entry line (braking at the limit)
    reserves its plan of accelerating from now, unconditionally; then the others, nearest to the box
    first and only the front-most unreserved one per arm, ask for the same plan, and get it if no tile
    is held then and they keep their distance on shared lanes. Whoever gets none approaches as in AIM,
    able to stop before the line. A vehicle granted a plan accelerates, so the plan it reserves the
    next step is the one it reserved before; a vehicle refused that can still stop does. There is no
    hold-the-speed proposal: a vehicle holding a speed could not tell, from its state, which plan it is
    on once it cannot stop any more.
    """

    name = "aim-replan"
    labels_any_state = True
    human_drivers = False

    def reset(self, context: EpisodeContext) -> None:
        if context.scenario.has_humans:
            raise ConfigError(f"controller '{self.name}' does not plan around human drivers: use 'aim'")
        super().reset(context)
        self._held: dict[int, tuple[Plan, tuple[np.ndarray, np.ndarray]]] = {}
        """Each vehicle's plan and (step, tile) cells reserved at the last step, cleared at the next."""

    def act(self, obs: Observation) -> np.ndarray:
        dt, lim = self.ctx.dt_s, self.ctx.accel_limit_mps2
        step = int(round(obs.time_s / dt))
        last, self._held = self._held, {}
        for _, (steps, tiles) in last.values():
            self.table.owner[steps, tiles] = -1
        self.plans = [None] * len(self.plans)
        driving = [i for i, st in enumerate(obs.status_codes) if st == DRIVING]
        committed = {i for i in driving if not self._can_stop(i, obs)}
        for i in committed:
            self._hold(i, *self._accelerate(i, obs, step, last))
        blocked_arms = set()
        for i in sorted((i for i in driving if i not in committed), key=lambda i: -obs.route_pos[i]):
            arm = self.ctx.routes[i].origin
            if arm in blocked_arms:
                continue
            plan, (steps, tiles) = self._accelerate(i, obs, step, last)
            if self.table.is_free(steps, tiles) and self._spaced(i, plan):
                self._hold(i, plan, (steps, tiles))
            else:
                blocked_arms.add(arm)
        accel = [0.0] * len(self.plans)
        for i in driving:
            plan = self.plans[i]
            if plan is not None:
                k = step - plan.start_step + 1
                a = ((plan.speed_list[k] if k < len(plan.speed_list) else self.ctx.v_max_mps) - obs.speed[i]) / dt
            else:
                a = self._approach(i, obs, driving)
            accel[i] = lim if a > lim else (-lim if a < -lim else a)
        return np.array(accel)

    def _can_stop(self, i: int, obs: Observation) -> bool:
        room = self.ctx.routes[i].box_entry_m - self.cfg.stop_margin_m - obs.route_pos[i]
        return room > 0 and obs.speed[i] ** 2 / (2 * self.ctx.accel_limit_mps2) <= room + 1e-6

    def _accelerate(self, i: int, obs: Observation, step: int, last: dict) -> tuple[Plan, tuple]:
        """The plan of accelerating from now and its cells. A vehicle that held one at the last step and
        is where it put it (to 1e-6 m and m/s) keeps that one: accelerating on from there is the same
        plan and, from now on, the same cells, up to the rounding of a cell boundary that a 1e-6 m
        shift can move. That spares the replay and the tile mapping on most steps (docs/performance.md)."""
        pos, speed = obs.route_pos[i], obs.speed[i]
        if i in last:
            plan, cells = last[i]
            k = step - plan.start_step
            if k < len(plan.speed_list) and abs(plan.pos_m[k] - pos) < 1e-6 and abs(plan.speed_list[k] - speed) < 1e-6:
                return plan, cells
        route, ctx = self.ctx.routes[i], self.ctx
        v, s = play_forward(pos, speed, pos, route.length_m, ctx.dt_s, ctx.v_max_mps, ctx.accel_limit_mps2)
        plan = Plan(step, v, s)
        return plan, tile_cells(plan, self.cover[i], self.buffer_steps)

    def _hold(self, i: int, plan: Plan, cells: tuple[np.ndarray, np.ndarray]) -> None:
        self.table.reserve(*cells, i)
        self._held[i] = (plan, cells)
        self.plans[i] = plan
