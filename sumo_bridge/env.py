"""One episode at a time on the process's SUMO session: reset, step, reward, metrics.

`IntersectionEnv.step` is a template of small hooks: apply the accelerations, simulate one step,
register departures and arrivals, observe, find collisions, compute the reward, decide the end.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from sumo_bridge.errors import ConfigError, InsertionError
from sumo_bridge.geometry import candidate_pairs, rectangles_overlap
from sumo_bridge.netbuild import JUNCTION_TYPES, copy_offset_m, copy_prefix, net_file
from sumo_bridge.routes import RoutePath, check_arms, load_routes, route_id
from sumo_bridge.scenarios import HUMAN_TAG, STREAM_TAGS, Scenario, ScenarioConfig, VehicleSpec, check_network
from sumo_bridge.session import INSERT_OFFSET_M, StepEvents, SumoSession, VehicleType
from sumo_bridge.types import DRIVING, LEFT, WAITING, EpisodeContext, Observation


@dataclass(frozen=True)
class EnvConfig:
    """The simulated world and the paper's reward r = sum_i c1 (v_i - v_min)/(v_max - v_min) - c2 collision_i."""

    network: str = "four_way"
    dt_s: float = 0.1
    """Simulation step [s]."""
    v_max_mps: float = 13.89
    """Speed limit, the top of the speed clip and of the reward's normalisation [m/s]."""
    v_min_mps: float = 0.0
    accel_limit_mps2: float = 1.5
    """Commanded accelerations are clipped to [-limit, limit] [m/s^2]."""
    reward_speed_weight: float = 1.0
    """c1: reward per step of a vehicle driving at v_max."""
    reward_collision_penalty: float = 100.0
    """c2: charged once to each vehicle the first time it collides."""
    end_on_collision: bool = True
    remove_collided: bool = False
    """With end_on_collision off: the vehicles of a collision are taken out of the simulation (they count
    as having left, without a delay) and the episode goes on, as continuous flow's per-vehicle rate needs."""
    max_episode_s: float = 120.0
    """An episode still running after this is truncated and its vehicles count as stuck [s]."""
    vehicle: VehicleType = field(default_factory=VehicleType)
    speed_noise: float = 0.0
    """Velocity noise u_max: each driven vehicle's executed speed is the commanded one times 1 + u,
    u uniform in [-u_max, u_max], drawn per vehicle per step (then clipped to [0, v_max]). The draws
    of an episode depend on its scenario only. SUMO's own drivers are not perturbed. In an experiment
    file it applies to making the model (the dataset, DAgger's rollouts, the choice among kept models);
    the tables' evaluations set their own (none, or Table III's `evaluate.speed_noise`)."""

    max_in_area: int = 0
    """0: every vehicle enters at its scenario time. Else continuous flow: a vehicle enters only while
    fewer than this many are in the network, in scenario order, no earlier than its scenario time, and
    once the vehicle before it on its arm is `entry_gap_m` beyond a car length along."""
    entry_gap_m: float = 5.0
    admit_until_s: float = 0.0
    """Continuous flow: vehicles not let in by this time never enter (0: no limit) [s]."""
    hold_in_flow: bool = True
    """Continuous flow, commanded vehicles: one whose turn has come on its arm enters only once it could
    stop behind the vehicle ahead of it (`IntersectionEnv._stops_behind`), as if it had slowed upstream
    for the queue. A coordinator can keep an arm's queue short enough only while the box takes vehicles
    from it; an arm filled to its entry (more vehicles let into the area than it can queue, under noise)
    would otherwise take the next at its entry speed into the back of the queue. The wait counts in its
    delay. Under SUMO's own rules every vehicle enters as the gate lets it."""
    hold_behind_humans: bool = True
    """Mixed traffic, commanded vehicles: one due to enter an arm that a human driver entered before it
    waits at the entry until it could stop behind the vehicle ahead of it (`IntersectionEnv._stops_behind`),
    and the vehicles after it on the arm wait behind it. A human may brake to a stop anywhere, so nothing a
    coordinator commands can keep room for a vehicle that enters at speed behind it; without humans the
    coordinators keep that room themselves. The wait counts in the vehicle's delay. Under SUMO's own
    rules every vehicle enters on time."""

    @property
    def entry_gate_m(self) -> float:
        """Continuous flow: a vehicle enters an arm only once the one let in before it has its front beyond
        this route position (a car length and the gap past where it entered) [m]."""
        return 2 * self.vehicle.length_m + INSERT_OFFSET_M + self.entry_gap_m

    def __post_init__(self) -> None:
        check_network(self.network)
        if self.max_in_area < 0 or self.entry_gap_m < 0 or self.admit_until_s < 0:
            raise ConfigError(f"max_in_area and entry_gap_m must be >= 0, got {self.max_in_area}, {self.entry_gap_m}")
        if not 0 <= self.speed_noise < 1:
            raise ConfigError(f"speed_noise must be in [0, 1), got {self.speed_noise}")
        if self.dt_s <= 0 or self.max_episode_s <= 0:
            raise ConfigError("dt_s and max_episode_s must be > 0")
        if not 0 <= self.v_min_mps < self.v_max_mps:
            raise ConfigError(f"need 0 <= v_min_mps < v_max_mps, got {self.v_min_mps}, {self.v_max_mps}")
        if self.accel_limit_mps2 <= 0:
            raise ConfigError(f"accel_limit_mps2 must be > 0, got {self.accel_limit_mps2}")


ENTRY_CLEARANCE_M = 1.0
"""Single interactions: the least gap [m] a vehicle entering an arm can have to the one that entered it
`min_headway_s` before, when that one has accelerated at the limit since (the coordinators' default
follow gap)."""


def check_scenario(cfg: EnvConfig, scenario: ScenarioConfig) -> None:
    """Refuse scenarios this env cannot run as drawn: vehicles that enter faster than the speed limit, or
    that enter an arm so soon after the one before that even its fastest start leaves them no room
    behind it (they would collide however they are driven)."""
    v0 = scenario.entry_speed_mps
    if v0 > cfg.v_max_mps + 1e-9:
        raise ConfigError(f"scenario.entry_speed_mps ({v0}) must be at most env.v_max_mps ({cfg.v_max_mps})")
    if scenario.flow_s > 0 or scenario.n_vehicles < 2:
        return  # continuous flow lets a vehicle in only behind room (`EnvConfig.entry_gate_m`)
    steps = int(round(math.ceil(scenario.min_headway_s / scenario.time_step_s - 1e-9) * scenario.time_step_s / cfg.dt_s))
    need = cfg.vehicle.length_m + ENTRY_CLEARANCE_M
    covered = _fastest_start_m(v0, need, cfg)
    if steps < len(covered) - 1:
        least = (len(covered) - 1) * cfg.dt_s
        raise ConfigError(f"scenario.min_headway_s ({scenario.min_headway_s}) is too short for entry_speed_mps "
                          f"{v0}: by the next entry on its arm a vehicle covers at most {covered[steps]:.2f} m, "
                          f"less than a car length and {ENTRY_CLEARANCE_M} m ({need:.2f} m): no room to keep the "
                          f"two apart; use at least {least:.2f} s")


def _fastest_start_m(v0_mps: float, need_m: float, cfg: EnvConfig) -> list[float]:
    """Distance covered after 0, 1, 2, ... steps accelerating at the limit from `v0_mps` up to v_max, until
    the first step that covers `need_m` [m]."""
    a, dt, vmax = cfg.accel_limit_mps2, cfg.dt_s, cfg.v_max_mps
    out, v = [0.0], v0_mps
    while out[-1] < need_m - 1e-9:
        v = min(v + a * dt, vmax)
        out.append(out[-1] + v * dt)
    return out


class StepResult(NamedTuple):  # a NamedTuple: built every step, and cheaper than a frozen dataclass
    obs: Observation
    reward: float
    terminated: bool
    truncated: bool
    collided: tuple[tuple[int, int], ...]
    """Pairs of vehicle indices found colliding in this step, by either check."""


def sumo_seed(scenario: Scenario) -> int:
    """SUMO's random seed for an episode its drivers take part in: the suite's fixed one where they drive
    without imperfection (nothing is drawn), else one of the scenario's own, so that its drivers'
    imperfection is the same whatever ran before it."""
    if scenario.human_sigma <= 0:
        return 0
    tag = [HUMAN_TAG, STREAM_TAGS.get(scenario.stream, 0), scenario.seed, scenario.index]
    return int(np.random.SeedSequence(tag).generate_state(1)[0] % (2**31 - 2)) + 1


def _braking_m(speed_mps: float, decel_mps2: float, dt_s: float, scale: float) -> float:
    """Distance covered braking at `decel_mps2` from `speed_mps` to a stop, step by step, every executed
    speed times `scale` [m]."""
    m = int(speed_mps / (decel_mps2 * dt_s) + 1e-9)
    return scale * dt_s * (m * speed_mps - decel_mps2 * dt_s * m * (m + 1) / 2) if m > 0 else 0.0


def free_flow_steps(route_pos_m: float, speed_mps: float, route: RoutePath, cfg: EnvConfig) -> int:
    """Steps a lone vehicle needs from here to leave, accelerating at the limit up to v_max."""
    s, v, steps = route_pos_m, speed_mps, 0
    while s <= route.length_m:
        v = min(v + cfg.accel_limit_mps2 * cfg.dt_s, cfg.v_max_mps)
        s += v * cfg.dt_s
        steps += 1
    return steps


def _truncation_step(dt_s: float, max_episode_s: float) -> int:
    """The first step count k with k dt >= the episode limit (to 1e-9 s), as every step would test it."""
    k = max(0, int(max_episode_s / dt_s) - 2)
    while k * dt_s < max_episode_s - 1e-9:
        k += 1
    return k


class IntersectionEnv:
    """Episodes of one network and junction type on this process's SUMO session."""

    def __init__(self, cfg: EnvConfig, junction_type: str = "priority", net_path: Path | None = None,
                 copy: int = 0, copies: int = 1, session: SumoSession | None = None) -> None:
        """`net_path` replaces the built net with a user's net of the same layout (edge ids `A_in`, `A_out`).

        With `copies` > 1 this env plays its episodes on copy `copy` of a tiled net, in a `session`
        shared with the envs of the other copies (see `step_together`); positions it reports are
        relative to its copy's centre, as on the single net.
        """
        if junction_type not in JUNCTION_TYPES:
            raise ConfigError(f"unknown junction type '{junction_type}' (known: {', '.join(JUNCTION_TYPES)})")
        self.cfg = cfg
        self.junction_type = junction_type
        self.copies = copies
        self._prefix = copy_prefix(copy, copies)
        self._origin = copy_offset_m(copy, copies)
        path = net_file(cfg.network, junction_type, copies=copies) if net_path is None else Path(net_path)
        if net_path is not None:
            check_arms(path, cfg.network)
        self.session = SumoSession(path, cfg.dt_s, cfg.vehicle) if session is None else session
        self.routes: dict[str, RoutePath] = load_routes(path, cfg.network, self._prefix)
        for r in self.routes.values():
            self.session.add_route(r.route_id, r.edges)
        self._after_human: list[bool] = []
        self._route_start = {r.route_id: self._start_of(r) for r in self.routes.values()}
        """Per route: entry x, y and angle, destination, lane offsets, in this copy's frame (set once)."""
        self._free_flow_memo: dict[tuple[str, float, float], int] = {}
        self._last_step = _truncation_step(cfg.dt_s, cfg.max_episode_s)
        """The step whose end truncates the episode."""

    def _start_of(self, r: RoutePath) -> tuple:
        ox, oy = self._origin
        return (float(r.points_xy_m[0, 0]) - ox, float(r.points_xy_m[0, 1]) - oy, float(r.angle_deg_at(0.0)),
                (float(r.destination_xy_m[0]) - ox, float(r.destination_xy_m[1]) - oy),
                dict(zip(r.lanes, r.lane_start_m.tolist())))

    # ---- episode start -------------------------------------------------------------------------
    def reset(self, scenario: Scenario, drive: bool = True) -> Observation:
        """Start an episode; with `drive` the caller sets every speed, else SUMO's own rules do."""
        self.begin(scenario, drive)
        return self.absorb(self.session.step()).obs

    def begin(self, scenario: Scenario, drive: bool = True) -> None:
        """Schedule an episode; its first observation comes with the next simulation step."""
        if scenario.network != self.cfg.network:
            raise ConfigError(f"scenario is for {scenario.network}, the env runs {self.cfg.network}")
        sumo_drives = not drive or scenario.has_humans
        if self.copies > 1:
            if sumo_drives:
                raise ConfigError("SUMO's own drivers need a simulation of their own per episode, not a tiled "
                                  "net (human-driven vehicles: run them one episode at a time)")
            for vid in getattr(self, "ids", []):
                self.session.remove(vid)
        elif sumo_drives:
            self.session.reload(sumo_seed(scenario))
        else:
            self.session.clear()
        self.drive = drive
        self._noise = None
        if self.cfg.speed_noise > 0:
            tag = [0x401CE, STREAM_TAGS.get(scenario.stream, 0), scenario.seed, scenario.index]
            self._noise = np.random.default_rng(np.random.SeedSequence(tag))
        self.schedule(scenario, hold=drive)
        self._init_state(len(scenario.vehicles))
        self.step_count = -1
        if self.pending:
            self._admit()

    def schedule(self, scenario: Scenario, hold: bool = False) -> None:
        """Add the scenario's vehicles to the simulation, each at its entry step from now; with `hold`
        (commanded vehicles) those that may have to wait behind a human driver are let in later."""
        self.scenario = scenario
        # Ids depend on the slot alone: SUMO breaks some ties by vehicle id, so results must not see history.
        self.ids = [f"{self._prefix}v{i:02d}" for i in range(len(scenario.vehicles))]
        self._index = {vid: i for i, vid in enumerate(self.ids)}
        self.vehicle_routes = tuple(self.routes[route_id(v.origin, v.destination)] for v in scenario.vehicles)
        self.entry_steps = [round(v.entry_time_s / self.cfg.dt_s) for v in scenario.vehicles]
        self.pending: list[int] = []
        """Vehicles not yet let in (continuous flow), in order."""
        self.held: list[int] = []
        """Vehicles let in by `_let_in_held` rather than at their scenario time, in order."""
        self.due_step = list(self.entry_steps)
        """The step each vehicle's delay counts from: its scenario time, or in continuous flow its entry."""
        self._after_human = self._after_a_human(scenario) if hold and self.cfg.hold_behind_humans \
            else [False] * len(scenario.vehicles)
        """Per vehicle: commanded, due on an arm after a human driver (`hold_behind_humans`)."""
        in_flow = hold and self.cfg.hold_in_flow and self.cfg.max_in_area > 0
        self._stops_first = [after or (in_flow and not v.human)
                             for after, v in zip(self._after_human, scenario.vehicles)]
        """Per vehicle: let in only once it could stop behind the vehicle ahead (`hold_in_flow`,
        `hold_behind_humans`)."""
        if self.cfg.max_in_area:
            self.pending = list(range(len(scenario.vehicles)))[::-1]  # popped from the end
            self.admitted_step = [1 << 62] * len(scenario.vehicles)
            self.due_step = None
            return
        self.admitted_step = [0] * len(scenario.vehicles)
        self.held = self._may_wait(scenario, self._after_human)
        held, start = set(self.held), self.session.step_index
        for i, (vid, v, route, k) in enumerate(zip(self.ids, scenario.vehicles, self.vehicle_routes, self.entry_steps)):
            if i not in held:
                self.session.add_vehicle(vid, route.route_id, start + k, v.entry_speed_mps, self._sigma(v))

    @staticmethod
    def _after_a_human(scenario: Scenario) -> list[bool]:
        """Per vehicle: commanded, with a human driver before it on its arm."""
        out, humans_on = [], set()
        for v in scenario.vehicles:  # in entry order
            out.append(not v.human and v.origin in humans_on)
            if v.human:
                humans_on.add(v.origin)
        return out

    @staticmethod
    def _may_wait(scenario: Scenario, after_human: list[bool]) -> list[int]:
        """Per arm, from the first commanded vehicle after a human driver on it, that vehicle and every one
        after it: one of them may have to wait (`hold_behind_humans`), and an arm keeps its order."""
        out, holding = [], set()
        for i, v in enumerate(scenario.vehicles):
            if after_human[i]:
                holding.add(v.origin)
            if v.origin in holding:
                out.append(i)
        return out

    def _sigma(self, v: VehicleSpec) -> float:
        """Driver imperfection of vehicle v's type: the scenario's for a human driver, else none."""
        return self.scenario.human_sigma if v.human else 0.0

    def _admit(self) -> None:
        """Continuous flow: let in the next vehicles while the area has room (they enter next step)."""
        cfg, pending = self.cfg, self.pending
        if cfg.admit_until_s and (self.step_count + 1) * cfg.dt_s > cfg.admit_until_s + 1e-9:
            self.dropped += len(pending)
            pending.clear()
            return
        # every vehicle let in has either not departed yet, or is driving, or has left
        room = cfg.max_in_area - (self.admitted - self._left)
        while pending and room > 0:
            i = pending[-1]
            if self.entry_steps[i] > self.step_count + 1 or not self._arm_clear(i):
                return
            pending.pop()
            self.admitted += 1
            self.admitted_step[i] = self.entry_steps[i] = self.step_count + 1
            self._next_check_step = min(self._next_check_step, self.step_count + 1)
            v = self.scenario.vehicles[i]
            self.session.add_vehicle(self.ids[i], self.vehicle_routes[i].route_id, self.session.step_index,
                                     v.entry_speed_mps, self._sigma(v))
            room -= 1

    def _let_in_held(self) -> None:
        """Let in each held vehicle that is due and whose arm is clear (`_arm_clear`), in order on its arm;
        it enters next step."""
        blocked = set()
        for i in list(self.held):
            origin = self.scenario.vehicles[i].origin
            if origin in blocked:
                continue
            blocked.add(origin)  # the vehicles after it on its arm wait at least a step behind it
            if self.entry_steps[i] > self.step_count + 1 or not self._arm_clear(i):
                continue
            self.held.remove(i)
            self.entry_steps[i] = self.step_count + 1
            self._next_check_step = min(self._next_check_step, self.step_count + 1)
            v = self.scenario.vehicles[i]
            self.session.add_vehicle(self.ids[i], self.vehicle_routes[i].route_id, self.session.step_index,
                                     v.entry_speed_mps, self._sigma(v))

    def _arm_clear(self, i: int) -> bool:
        """The vehicle let in before i on its arm has entered and moved a car length plus the gap on, and
        if i is commanded and enters in continuous flow or after a human driver did (`_stops_first`), i
        could stop behind it (`_stops_behind`)."""
        origin = self.scenario.vehicles[i].origin
        need = self.cfg.entry_gate_m
        for j in range(i - 1, -1, -1):
            if self.scenario.vehicles[j].origin == origin and self.admitted_step[j] < 1 << 62:
                if self.status[j] != DRIVING:
                    return self.status[j] == LEFT
                if self.route_pos[j] < need:
                    return False
                # in continuous flow, or after a human who may brake to a stop anywhere, no coordinator can
                # be counted on to have left i room at the entry
                return not self._stops_first[i] or self._stops_behind(i, j)
        return True

    def _stops_behind(self, i: int, j: int) -> bool:
        """Whether commanded i, entering now, could stop behind j, the vehicle ahead of it: braking at the
        acceleration limit from its entry speed (every executed speed at the noise's top bound) it stops a
        car length and the vehicle type's min gap behind where j stops braking at its hardest (a human
        driver at the type's emergency decel, a commanded vehicle at the limit, speeds at the noise's low
        bound), or j's rear is off the arm by then."""
        c, v = self.cfg, self.cfg.vehicle
        if self.route_pos[j] - v.length_m >= self.vehicle_routes[j].box_entry_m:
            return True
        mine = v.length_m + INSERT_OFFSET_M + _braking_m(self.scenario.vehicles[i].entry_speed_mps,
                                                         c.accel_limit_mps2, c.dt_s, 1.0 + c.speed_noise)
        if self.human[j]:
            theirs = _braking_m(self.speed[j], v.emergency_decel_mps2, c.dt_s, 1.0)
        else:
            theirs = _braking_m(self.speed[j], c.accel_limit_mps2, c.dt_s, 1.0 - c.speed_noise)
        return mine <= self.route_pos[j] + theirs - v.length_m - v.min_gap_m

    def _init_state(self, n: int) -> None:
        # Per-vehicle state lives in plain lists: for at most 12 vehicles a step costs far less in
        # Python arithmetic than in numpy calls, and the step is the hot path of every tool.
        routes = self.vehicle_routes
        self.human = tuple(v.human for v in self.scenario.vehicles)
        """Per vehicle: driven by SUMO's driver model, never commanded."""
        self._automated_ids = [vid for vid, h in zip(self.ids, self.human) if not h] if any(self.human) else []
        """What a human driver does not yield to at the junction (docs/design.md, "Mixed traffic")."""
        self.status = [WAITING] * n
        self.driving: list[int] = []
        """Indices of the vehicles in the network, ascending."""
        self._left = 0
        self._next_check_step = 0
        self._geometry_due = 0
        self._top_speed_mps = max(self.cfg.v_max_mps, self.cfg.vehicle.max_speed_mps)
        """First step at which two footprints could touch; a departure makes it now."""
        self.route_pos = [0.0] * n
        self.speed = [0.0] * n
        self._commanded: list[float | None] = [None] * n
        """Per vehicle, the speed last set in SUMO (None: none yet)."""
        starts = [self._route_start[r.route_id] for r in routes]
        self.x = [st[0] for st in starts]
        self.y = [st[1] for st in starts]
        self.angle = [st[2] for st in starts]
        self._dest = tuple(st[3] for st in starts)
        self._lane_offsets = [st[4] for st in starts]
        self._odometer_offset = [0.0] * n
        self.depart_step = [-1] * n
        self.exit_step = [-1] * n
        self.free_flow = [0] * n
        self.collided = [False] * n
        self.dropped = 0
        """Continuous flow: vehicles that never entered (still waiting at admit_until_s)."""
        self.admitted = 0
        """Continuous flow: vehicles let in so far."""
        self.collision_sumo = False
        self.collision_geometric = False
        self.collision_pairs: set[tuple[int, int]] = set()
        """Every pair of vehicles found colliding in the episode."""

    @property
    def context(self) -> EpisodeContext:
        c = self.cfg
        return EpisodeContext(self.scenario, self.vehicle_routes, tuple(self.routes.values()), c.dt_s, c.v_max_mps,
                              c.accel_limit_mps2, c.vehicle.length_m, c.vehicle.width_m,
                              c.vehicle.length_m + INSERT_OFFSET_M, c.max_in_area > 0, c.speed_noise, c.entry_gate_m,
                              c.admit_until_s if c.max_in_area > 0 else 0.0, tuple(self._after_human),
                              c.vehicle.min_gap_m)

    # ---- one step --------------------------------------------------------------------------------
    def step(self, accel_mps2: np.ndarray | None = None) -> StepResult:
        """Advance one step; `accel_mps2` (n,) is required when driving and ignored otherwise."""
        self.apply(accel_mps2)
        return self.absorb(self.session.step())

    def apply(self, accel_mps2: np.ndarray | None) -> None:
        """Command the speeds of the coming step."""
        if not self.drive:
            return
        accel = accel_mps2.tolist() if isinstance(accel_mps2, np.ndarray) else accel_mps2
        if accel is None or len(accel) != len(self.speed):
            raise ValueError(f"need {len(self.speed)} accelerations, got {accel_mps2!r}")
        lim, dt, vmax = self.cfg.accel_limit_mps2, self.cfg.dt_s, self.cfg.v_max_mps
        noise = None
        if self._noise is not None:
            u = self.cfg.speed_noise
            noise = self._noise.uniform(-u, u, size=len(self.speed)).tolist()
        human, speed, ids, set_speed = self.human, self.speed, self.ids, self.session.set_speed
        commanded = self._commanded
        for i in self.driving:
            if human[i]:  # SUMO drives it; a command to it is ignored
                continue
            a = accel[i]
            a = 0.0 if a != a else (lim if a > lim else (-lim if a < -lim else a))  # NaN counts as 0
            v = speed[i] + a * dt
            if noise is not None:
                v *= 1.0 + noise[i]
            v = vmax if v > vmax else (0.0 if v < 0.0 else v)
            if v != commanded[i]:  # SUMO keeps a set speed until it is set again: cruising costs no call
                set_speed(ids[i], v)
                commanded[i] = v

    def absorb(self, events: StepEvents) -> StepResult:
        """Take in what the simulation step did to this env's vehicles (others' are ignored)."""
        departed, arrived, collisions = events
        self.step_count += 1
        if departed or arrived:
            self._register(departed, arrived)
        if self.step_count >= self._next_check_step:
            self._check_insertions()
        self._observe()
        if self.pending:
            self._admit()
        if self.held:
            self._let_in_held()
        pairs = self._collisions(collisions) if collisions or self.step_count >= self._geometry_due else ()
        reward = self._reward(pairs)
        if pairs:
            self.collision_pairs.update(pairs)
            if self.cfg.remove_collided and not self.cfg.end_on_collision:
                self._remove_collided(pairs)
        terminated = self._left + self.dropped == len(self.status) or (self.cfg.end_on_collision and bool(pairs))
        return StepResult(self.observation(reward), reward, terminated, self.step_count >= self._last_step, pairs)

    def _remove_collided(self, pairs: tuple[tuple[int, int], ...]) -> None:
        for i in sorted({k for pair in pairs for k in pair}):
            if self.status[i] == DRIVING:
                self.session.remove(self.ids[i])
                self.status[i], self.speed[i] = LEFT, 0.0
                self.x[i], self.y[i] = self._dest[i]
                self.driving.remove(i)
                self._left += 1

    def _register(self, departed: tuple[str, ...], arrived: tuple[str, ...]) -> None:
        for vid in arrived:
            i = self._index.get(vid)
            if i is not None and self.status[i] == DRIVING:
                self.status[i], self.exit_step[i], self.speed[i] = LEFT, self.step_count, 0.0
                self.route_pos[i] = self.vehicle_routes[i].length_m
                self.x[i], self.y[i] = self._dest[i]
                self.driving.remove(i)
                self._left += 1
        for vid in departed:
            i = self._index.get(vid)
            if i is not None:
                self.status[i], self.depart_step[i] = DRIVING, self.step_count
                self.driving.append(i)
                self._geometry_due = self.step_count
                lane, lane_pos = self.session.lane_position(vid)
                # Odometer plus this offset is the route position (checked exact to 1e-13 m).
                self._odometer_offset[i] = self._lane_offsets[i][lane] + lane_pos
                self.free_flow[i] = self._free_flow(i)
                if self.drive and not self.human[i]:
                    self.session.take_control(vid)
                elif self.drive and self._automated_ids:
                    self.session.ignore_at_junctions(vid, self._automated_ids)
        self.driving.sort()

    def _free_flow(self, i: int) -> int:
        """`free_flow_steps` of vehicle i from where it entered; entries repeat, so each is worked out once."""
        route, speed = self.vehicle_routes[i], self.scenario.vehicles[i].entry_speed_mps
        key = (route.route_id, self._odometer_offset[i], speed)
        steps = self._free_flow_memo.get(key)
        if steps is None:
            steps = self._free_flow_memo[key] = free_flow_steps(key[1], speed, route, self.cfg)
        return steps

    def _check_insertions(self) -> None:
        pending = set(self.pending) | set(self.held)
        waiting = [self.entry_steps[i] for i, st in enumerate(self.status) if st == WAITING and i not in pending]
        self._next_check_step = min(waiting, default=1 << 62)
        for i, st in enumerate(self.status):
            if st == WAITING and i not in pending and self.entry_steps[i] <= self.step_count:
                v = self.scenario.vehicles[i]
                raise InsertionError(f"SUMO did not insert vehicle {i} ({v.origin}->{v.destination}) at "
                                     f"{v.entry_time_s:.1f} s of scenario {self.scenario.index}")

    def _observe(self) -> None:
        driving = self.driving
        if not driving:
            return
        ids, xs, ys, speed, angle, route_pos, offset = (self.ids, self.x, self.y, self.speed, self.angle,
                                                        self.route_pos, self._odometer_offset)
        ox, oy = self._origin
        position, get_speed, get_angle, odometer = self.session.readers
        for i in driving:
            vid = ids[i]
            x, y = position(vid, False)
            xs[i], ys[i], route_pos[i] = x - ox, y - oy, offset[i] + odometer(vid)
            speed[i], angle[i] = get_speed(vid), get_angle(vid)

    def _collisions(self, sumo_pairs: tuple[tuple[str, str], ...]) -> tuple[tuple[int, int], ...]:
        found: set[tuple[int, int]] = set()
        for a, b in sumo_pairs:
            if a in self._index and b in self._index:
                found.add(tuple(sorted((self._index[a], self._index[b]))))
                self.collision_sumo = True
        if self.step_count >= self._geometry_due:
            self._geometric_collisions(found)
        return tuple(sorted(found)) if found else ()

    def _geometric_collisions(self, found: set[tuple[int, int]]) -> None:
        v = self.cfg.vehicle
        pairs, slack_m = candidate_pairs(self.driving, self.x, self.y, v.length_m, v.width_m)
        # Two fronts close in by at most 2 v_max dt a step, so the pairs now out of reach stay so for
        # this many steps; a pair within reach is looked at again next step.
        if pairs:
            self._geometry_due = self.step_count + 1
        elif slack_m == math.inf:
            self._geometry_due = 1 << 62
        else:
            self._geometry_due = self.step_count + int(slack_m / (2 * self._top_speed_mps * self.cfg.dt_s))
        for i, j in pairs:
            if rectangles_overlap((self.x[i], self.y[i], self.angle[i]), (self.x[j], self.y[j], self.angle[j]),
                                  v.length_m, v.width_m):
                found.add((i, j))
                self.collision_geometric = True

    def _reward(self, pairs: tuple[tuple[int, int], ...]) -> float:
        c = self.cfg
        speed, v_min = self.speed, c.v_min_mps
        if v_min == 0.0:  # the same sum, without a subtraction per vehicle
            speed_term = sum(map(speed.__getitem__, self.driving)) / c.v_max_mps
        else:
            speed_term = sum([speed[i] - v_min for i in self.driving]) / (c.v_max_mps - v_min)
        if not pairs:
            return c.reward_speed_weight * speed_term
        newly = {k for pair in pairs for k in pair if not self.collided[k]}
        for k in newly:
            self.collided[k] = True
        return c.reward_speed_weight * speed_term - c.reward_collision_penalty * len(newly)

    def observation(self, reward: float = 0.0) -> Observation:
        return Observation(round(self.step_count * self.cfg.dt_s, 9), tuple(self.x), tuple(self.y), tuple(self.speed),
                           tuple(self.angle), self._dest, tuple(self.route_pos), tuple(self.status), reward, self.human)

    # ---- episode summary -----------------------------------------------------------------------
    def delays_s(self) -> np.ndarray:
        """Per vehicle: time to leave beyond a lone vehicle's from the same entry, counted from its scenario
        time (a vehicle held at the entry waits on its delay; in continuous flow from its entry) (NaN if it
        did not) [s]."""
        start = self.depart_step if self.due_step is None else self.due_step
        exit_step, start, free = (np.array(a) for a in (self.exit_step, start, self.free_flow))
        done = exit_step >= 0
        return np.where(done, np.round((exit_step - start - free) * self.cfg.dt_s, 6), np.nan)

    def close(self) -> None:
        self.session.clear()
