"""The safety filter: its corrections on hand-made states, and adversaries judged by both collision checks."""
from __future__ import annotations

from dataclasses import replace

import math

import numpy as np
import pytest

from aim.safety import (FilterConfig, SafetyFilter, Supervisor, _max_speed_stopping_within, _pieces_answer,
                        brake_spread_m, envelope_warning, go_spread_m, next_speed, slow_edge, stop_distance_m)
from experiments.registry import make_controller
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.episode import run_episode
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import Scenario, ScenarioConfig, VehicleSpec
from sumo_bridge.types import DRIVING, LEFT, WAITING, Observation

pytestmark = pytest.mark.sumo

B, DT = 1.5, 0.1


@pytest.fixture
def world(make_env):
    """A supervisor on the 4-way net for a hand-made scenario: (routes by origin, destination) -> context."""
    env = make_env("four_way")

    def make(pairs, noise=0.0, entry_times_s=None, cfg=FilterConfig()):
        times = entry_times_s or (0.0,) * len(pairs)
        vehicles = tuple(VehicleSpec(t, o, d, 10.0) for t, (o, d) in zip(times, pairs))
        env.scenario = Scenario("four_way", vehicles)
        env.vehicle_routes = tuple(env.routes[f"{o}_to_{d}"] for o, d in pairs)
        ctx = replace(env.context, speed_noise=noise)
        sup = Supervisor(cfg)
        sup.reset(ctx)
        return sup, ctx

    return make


def observe(time_s, pos, speed, status=None):
    n = len(pos)
    status = status or (DRIVING,) * n
    zeros = (0.0,) * n
    return Observation(time_s, zeros, zeros, tuple(speed), zeros, ((0.0, 0.0),) * n, tuple(pos), tuple(status))


def test_two_vehicles_meeting_exactly_at_the_conflict_point_cross_one_after_the_other(world):
    sup, ctx = world([("N", "S"), ("E", "W")])
    # Both 40 m before the box at 10 m/s, both proposing full acceleration: they would meet in the middle.
    obs = observe(0.0, [52.8, 52.8], [10.0, 10.0])
    accel = sup.correct(obs, np.array([1.5, 1.5]))
    committed = [t is not None for t in sup.tubes]
    assert committed.count(True) <= 1
    # whoever did not commit is held to a speed from which it can still stop before the line
    for i in range(2):
        if not committed[i]:
            v1 = next_speed(10.0, accel[i], DT, ctx.v_max_mps, 0.0)
            line = ctx.routes[i].box_entry_m - sup.cfg.stop_margin_m
            assert 52.8 + v1 * DT + stop_distance_m(v1, B, DT, 1.0) <= line + 1e-9


def blocked(sup):
    """Every tile held at every step by someone else: no reservation can be had."""
    sup.table.owner[:] = 99
    return sup


def at_stop_limit(line_m, v_mps):
    """The position from which braking at the limit stops exactly at the line."""
    return line_m - stop_distance_m(v_mps, B, DT, 1.0)


def test_a_vehicle_just_able_to_stop_is_braked_at_the_limit_and_stops_at_the_line(world):
    sup, ctx = world([("N", "S")])
    blocked(sup)
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    s, v = at_stop_limit(line, 8.0), 8.0
    for k in range(80):
        accel = sup.correct(observe(k * DT, [s], [v]), np.array([1.5]))
        braked = max(v - B * DT, 0.0)  # what full braking leaves
        v = next_speed(v, accel[0], DT, ctx.v_max_mps, 0.0)
        assert v == pytest.approx(braked, abs=1e-6)
        s += v * DT
    assert v == 0.0 and s <= line + 1e-6 and sup.stats.infeasible == 0


def test_a_vehicle_with_room_to_spare_keeps_its_proposal(world):
    sup, ctx = world([("N", "S")])
    blocked(sup)
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    accel = sup.correct(observe(0.0, [at_stop_limit(line, 8.0) - 5.0], [8.0]), np.array([0.7]))
    assert accel[0] == 0.7 and sup.stats.changed == 0


def test_a_vehicle_just_unable_to_stop_is_counted_infeasible_and_braked(world):
    sup, ctx = world([("N", "S")])
    blocked(sup)
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    accel = sup.correct(observe(0.0, [at_stop_limit(line, 8.0) + 0.05], [8.0]), np.array([1.5]))
    assert accel[0] == -1.5 and sup.stats.infeasible == 1


@pytest.mark.parametrize("patience_s", [0.0, 30.0])
def test_a_vehicle_crawling_towards_a_free_box_is_taken_across_once_its_patience_is_out(world, patience_s):
    sup, ctx = world([("N", "S")], cfg=FilterConfig(patience_s=patience_s))
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    s, v, committed_at = line - 20.0, 0.0, None
    for k in range(400):  # 40 s of a crawl that never comes near the point from which it can still stop
        accel = sup.correct(observe(k * DT, [s], [v]), np.array([0.01]))
        if sup.tubes[0] is not None and committed_at is None:
            committed_at = k
            assert accel[0] == B  # its tube: away at full acceleration
        elif committed_at is None:
            assert accel[0] == 0.01  # until then its proposals are kept
        v = next_speed(v, accel[0], DT, ctx.v_max_mps, 0.0)
        s += v * DT
    assert committed_at == (300 if patience_s else None)


def test_the_correction_is_the_least_one_at_the_noise_bound(world):
    u = 0.02
    sup, ctx = world([("N", "S")], noise=u)
    blocked(sup)
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    s, v = line - 38.0, 9.0  # full acceleration would leave it unable to stop in time
    accel = sup.correct(observe(0.0, [s], [v]), np.array([1.5]))[0]
    assert -1.5 <= accel < 1.5

    def stops(a):  # the next step at the worst end of the noise, then braking with speeds 2 % high and the spread
        v1 = next_speed(v, a, DT, ctx.v_max_mps, u)
        far = stop_distance_m(v1, B, DT, 1 + u) + sup.cfg.noise_sigmas * brake_spread_m(v1, B, DT, u)
        return s + v1 * DT + far <= line + 1e-9

    assert stops(accel) and not stops(accel + 1e-3)


def drive(sup, ctx, pos, speed, steps, proposal=1.5):
    """Play the filter's own dynamics (v' = v + a dt, s' = s + v' dt) for `steps` steps, every vehicle
    proposing `proposal`; returns the positions and speeds after each step (steps x vehicles)."""
    pos, speed, seen = list(pos), list(speed), []
    for k in range(steps):
        status = [DRIVING if s < r.length_m else LEFT for s, r in zip(pos, ctx.routes)]
        accel = sup.correct(observe(k * DT, pos, speed, status), np.full(len(pos), proposal))
        speed = [min(max(v + a * DT, 0.0), ctx.v_max_mps) for v, a in zip(speed, accel)]
        pos = [s + v * DT for s, v in zip(pos, speed)]
        seen.append((list(pos), list(speed)))
    return np.array([p for p, _ in seen]), np.array([v for _, v in seen])


@pytest.mark.parametrize("early", [False, True])
def test_a_vehicle_refused_the_box_is_offered_a_slow_profile_and_follows_it_exactly(world, early):
    sup, ctx = world([("N", "S"), ("E", "W")])
    sup.cfg = replace(sup.cfg, early_offers=early, check_invariant=True)
    pos, speed = drive(sup, ctx, [52.8, 52.8], [10.0, 10.0], 150)
    assert all(t is not None for t in sup.tubes) and sup.stats.infeasible == 0
    offered = [i for i, t in enumerate(sup.tubes) if t.offered]
    assert len(offered) == 1
    second = offered[0]
    tube = sup.tubes[second]
    k = np.arange(tube.start + 1, min(tube.end, 150))
    on_route = tube.hi[k - tube.start] < ctx.routes[second].length_m
    clear = ctx.routes[second].box_exit_m
    before = on_route & (tube.hi[k - tube.start] <= clear)
    # up to the box's exit both edges are the profile, and it is driven exactly; beyond, the slow edge lags
    assert np.array_equal(tube.hi[k[before] - tube.start], tube.lo[k[before] - tube.start])
    assert np.allclose(pos[k[on_route] - 1, second], tube.hi[k[on_route] - tube.start], atol=1e-6)
    assert (tube.lo <= tube.hi + 1e-9).all() and (tube.lo[k[on_route] - tube.start] < tube.hi[k[on_route] - tube.start]).any()
    assert speed[:, second].min() > 1.0  # it slowed to let the other through, without stopping
    plain, _ = world([("N", "S"), ("E", "W")])
    plain.cfg = replace(plain.cfg, offers=False, check_invariant=True)
    plain_pos, _ = drive(plain, ctx, [52.8, 52.8], [10.0, 10.0], 150)
    assert not any(t.offered for t in plain.tubes)  # refused, it braked and asked again
    assert (plain_pos[-1] >= [r.length_m for r in ctx.routes]).all()


def test_no_profile_is_offered_under_noise(world):
    sup, ctx = world([("N", "S"), ("E", "W")], noise=0.02)
    sup.cfg = replace(sup.cfg, early_offers=True)
    drive(sup, ctx, [52.8, 52.8], [10.0, 10.0], 30)
    assert not any(t is not None and t.offered for t in sup.tubes)


def test_time_buffers_widen_a_tube_under_noise_only(world):
    exact, ctx = world([("N", "S")])
    noisy, _ = world([("N", "S")], noise=0.02)
    obs = observe(0.0, [52.8], [10.0])
    exact._step, exact._obs = 0, obs
    tube = exact._accelerating_tube(0)
    cells_exact, _ = exact._cells(0, tube)
    cells_noisy, _ = noisy._cells(0, tube)
    # the same tube: without noise its cells run from entering a tile to leaving it, under noise they
    # are widened by AIM's time buffers on both sides
    assert len(cells_noisy[0]) > len(cells_exact[0])
    assert set(zip(*cells_exact)) <= set(zip(*cells_noisy))


@pytest.mark.parametrize("speed_mps", [0.0, 3.0, 10.0])
def test_a_tube_runs_to_the_end_of_the_route_under_noise(world, speed_mps):
    # lowered by the noise's spread, the slow edge must still leave the route: a tube that ended short
    # of it would make a slow vehicle on its exit lane look gone to the vehicles committing after it
    sup, ctx = world([("S", "E")], noise=0.02)
    sup._step, sup._obs = 0, observe(0.0, [ctx.routes[0].box_entry_m - 1.0], [speed_mps])
    tube = sup._accelerating_tube(0)
    assert tube.lo[-1] >= ctx.routes[0].length_m
    assert np.all(np.diff(tube.lo) >= 0) and np.all(tube.lo <= tube.hi + 1e-9)


@pytest.mark.parametrize("speed_mps", [0.0, 10.0])
def test_under_noise_the_slow_edge_stops_falling_behind_once_the_box_is_cleared(world, speed_mps):
    # beyond the box the edge holds a speed a vehicle keeps up with at the noise's bound: the margin
    # for noise stays near what it was at the box's end instead of growing with the open-loop spread
    sup, ctx = world([("S", "E")], noise=0.02)
    route, s = ctx.routes[0], ctx.routes[0].box_entry_m - 1.0
    sup._step, sup._obs = 0, observe(0.0, [s], [speed_mps])
    lo = sup._accelerating_tube(0).lo
    clear = sup.cover[0].last_s_m
    nominal, speeds = slow_edge(s, speed_mps, sup.cfg.commit_min_accel_mps2, DT, ctx.v_max_mps, 0.02, clear,
                                route.length_m + 50.0, int(round(sup.cfg.exit_slack_s / DT)))
    lag = nominal[:len(lo)] - lo
    at_clear = lag[int(np.searchsorted(nominal, clear))]
    open_loop = sup.cfg.noise_sigmas * go_spread_m(speeds[1:len(lo)], DT, 0.02)[-1]
    assert 0 < at_clear <= lag[-1] < 2 * at_clear < open_loop / 3


def test_a_free_follower_stays_behind_a_leader_that_brakes(world):
    sup, ctx = world([("N", "S"), ("N", "E")])
    blocked(sup)
    # leader 7 m ahead of the follower, both at 10 m/s: the leader's braking future bounds the follower
    obs = observe(0.0, [57.0, 50.0], [10.0, 10.0])
    accel = sup.correct(obs, np.array([-1.5, 1.5]))
    v1 = next_speed(10.0, accel[1], DT, ctx.v_max_mps, 0.0)
    leader_stop = 57.0 + stop_distance_m(10.0, B, DT, 1.0)
    assert 50.0 + v1 * DT + stop_distance_m(v1, B, DT, 1.0) <= leader_stop - sup.spacing_m + 1e-6
    assert accel[1] < 1.5


def test_a_vehicle_stopped_a_spacing_behind_a_stopped_leader_is_not_counted_infeasible(world):
    sup, ctx = world([("E", "S"), ("E", "W")])
    blocked(sup)
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    behind = float(np.nextafter(line - sup.spacing_m, np.inf))  # a spacing behind, up to rounding, as a run stops
    for _ in range(3):
        accel = sup.correct(observe(10.0, [line, behind], [0.0, 0.04]), np.array([0.0, 0.0]))
    assert sup.stats.infeasible == 0 and next_speed(0.04, accel[1], DT, ctx.v_max_mps, 0.0) == 0.0


def test_no_room_is_kept_for_an_entrant_the_env_holds_until_it_has_room(world):
    """Behind a human driver the env lets a commanded entrant in only once it could stop behind the vehicle
    ahead (`hold_behind_humans`): the vehicle ahead need not brake less for it; under noise it still must."""
    for noise, kept in ((0.0, False), (0.02, True)):
        sup, ctx = world([("N", "S"), ("N", "E")], noise=noise, entry_times_s=(0.0, 1.0))
        sup.reset(replace(ctx, held_on_entry=(False, True), hold_gap_m=2.5))
        blocked(sup)
        obs = observe(0.0, [ctx.entry_pos_m + 15.0, 0.0], [6.0, 0.0], (DRIVING, WAITING))
        accel = sup.correct(obs, np.array([-1.5, 0.0]))[0]
        assert (accel > -1.5) == kept


def test_a_vehicle_braking_ahead_of_an_entrant_is_raised_just_enough_to_leave_it_room(world):
    # vehicle 0 15 m past the entry at 6 m/s, braking; vehicle 1 enters its arm behind it at 10 m/s in 1 s
    sup, ctx = world([("N", "S"), ("N", "E")], entry_times_s=(0.0, 1.0))
    blocked(sup)
    obs = observe(0.0, [ctx.entry_pos_m + 15.0, 0.0], [6.0, 0.0], (DRIVING, WAITING))
    accel = sup.correct(obs, np.array([-1.5, 0.0]))[0]
    room = lambda a: sup._queue_room(0, sup._queue_of[0], a)
    assert not room(-1.5) and accel > -1.5
    assert room(accel) and not room(accel - 1e-3) and sup.stats.infeasible == 0


def test_a_vehicle_braking_ahead_of_one_that_must_make_room_for_an_entrant_is_raised_just_enough(world):
    # a queue of two on the east arm, 42 m and 33 m past the entry at 1 and 2 m/s, and an entrant in 1 s:
    # braking, the front vehicle would leave the one behind it too little room to get far enough ahead
    sup, ctx = world([("E", "W"), ("E", "S"), ("E", "N")], entry_times_s=(0.0, 0.0, 1.0))
    blocked(sup)
    e = ctx.entry_pos_m
    obs = observe(0.0, [e + 42.0, e + 33.0, 0.0], [1.0, 2.0, 0.0], (DRIVING, DRIVING, WAITING))
    accel = sup.correct(obs, np.array([-1.5, -1.5, 0.0]))
    room = lambda a: sup._queue_room(0, sup._queue_of[0], a)
    assert sup._queue_of[0].members == [0, 1] and not room(-1.5) and accel[0] > -1.5
    assert room(accel[0]) and not room(accel[0] - 1e-3) and sup.stats.infeasible == 0


@pytest.mark.parametrize("follower_m, restorable", [(27.5, True), (30.0, False)])
def test_a_vehicle_whose_follower_was_left_without_a_safe_action_leaves_it_what_room_it_can(world, follower_m,
                                                                                             restorable):
    # the follower, too close behind at 10 m/s, cannot stop behind its leader's braking future: it is
    # flagged; next step the leader, proposing to brake, is raised just enough to give it room, or,
    # where nothing does, as far as its own line allows; the leader itself is never flagged for it
    sup, ctx = world([("N", "S"), ("N", "E")])
    blocked(sup)
    obs = observe(0.0, [45.0, follower_m], [8.0, 10.0])
    sup.correct(obs, np.array([-1.5, 1.5]))
    assert sup._flagged == {1}
    accel = sup.correct(observe(0.1, [45.0, follower_m], [8.0, 10.0]), np.array([-1.5, -1.5]))[0]
    room = lambda a: sup._room_for_follower(0, 1, a)
    assert 0 not in sup._flagged and accel > -1.5
    if restorable:
        assert room(accel) and not room(accel - 1e-3)
    else:
        assert not room(1.5) and accel == pytest.approx(min(1.5, sup._stop_bound(0, sup.lines[0])))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_the_room_a_vehicle_can_make_for_an_entrant_is_judged_short_of_its_line(world, noise):
    # 60 m before its line at 12 m/s, 3 s before the entrant comes: full acceleration would carry it
    # where it can no longer stop before the line, so the room it is judged to make stops short of that
    sup, ctx = world([("N", "S"), ("N", "E")], noise=noise, entry_times_s=(0.0, 3.0))
    line = ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    s, v = line - 60.0, 12.0
    sup._step, sup._obs = 0, observe(0.0, [s, 0.0], [v, 0.0], (DRIVING, WAITING))
    pos, nominal = [s], [v]
    for k in range(30):
        sup._queue_step(pos, nominal, [line], None, k)
    end_s, end_v = pos[0], nominal[0] * (1 - noise)
    full_v = min(v + 30 * B * DT, ctx.v_max_mps)
    full_s = s + DT * sum(min(v + k * B * DT, ctx.v_max_mps) for k in range(1, 31)) * (1 - noise)
    assert full_s + sup._stop_far(full_v) > line + 10.0
    assert end_s + sup._stop_far(end_v) <= line + 1e-6 and end_s > s + 30 * DT * 6.0


@pytest.mark.parametrize("limit_mps2", [1.0, 1.5, 3.0])
def test_a_tube_slow_edge_never_outruns_its_fast_edge_whatever_the_acceleration_limit(world, limit_mps2):
    # the slow edge accelerates at filter.commit_min_accel_mps2 (1.5), but never beyond what the env lets a
    # vehicle do: with a limit of 1.0 it would outrun the fast edge and the tube's cells run backwards
    sup, ctx = world([("N", "S")])
    sup.reset(replace(ctx, accel_limit_mps2=limit_mps2))
    sup._step, sup._obs = 0, observe(0.0, [60.0], [4.0])
    tube = sup._accelerating_tube(0)
    on = tube.hi_on  # while the fast edge is on the route
    assert on > 10 and (tube.lo[:on] <= tube.hi[:on] + 1e-9).all()
    steps, tiles = sup._cells(0, tube)[0]  # the tiles it crosses, each from its entry to its exit
    assert len(steps) == len(tiles) > 0 and steps.min() >= 0


def test_a_queue_makes_room_for_entrants_only_while_they_can_still_enter(world):
    # continuous flow with entry closing at 100 s: a free vehicle at the back of the north arm, one more
    # due behind it; once no vehicle can enter any more the filter keeps no room for it
    sup, ctx = world([("N", "S"), ("N", "E")], entry_times_s=(0.0, 0.5))
    ctx = replace(ctx, continuous=True, admit_until_s=100.0)
    sup.reset(ctx)
    for time_s, queued in ((100.0, True), (100.3, False)):
        sup.correct(observe(time_s, [40.0, 0.0], [10.0, 0.0], (DRIVING, WAITING)), np.array([1.5, 0.0]))
        assert (0 in sup._queue_of) == queued, time_s


@pytest.mark.parametrize("entry_s, admitted", [(0.5, False), (8.0, True)])
def test_a_queue_witness_that_already_leaves_the_last_entrant_room_stops_early_with_the_same_answer(
        world, monkeypatch, entry_s, admitted):
    # one vehicle 8 m past the entry at 2 m/s and one more due on its arm: the queue's witness, run step
    # by step to the entrant's entry, admits it (or not); `_lets_in` gives the same answer, and where it
    # admits, stops as soon as the entrant would be admitted, well before its entry
    sup, ctx = world([("N", "S"), ("N", "E")], entry_times_s=(0.0, entry_s))
    state, line = (ctx.entry_pos_m + 8.0, 2.0), ctx.routes[0].box_entry_m - sup.cfg.stop_margin_m
    sup._step, sup._obs = 0, observe(0.0, [state[0], 0.0], [state[1], 0.0], (DRIVING, WAITING))
    pos, nominal, due = [state[0]], [state[1]], sup.entry_steps[1]
    for t in range(due):
        sup._queue_step(pos, nominal, [line], None, t)
    assert sup._admits(pos, nominal, 1, None, due) == admitted
    steps = []
    real = Supervisor._queue_step
    monkeypatch.setattr(Supervisor, "_queue_step", lambda self, *a: steps.append(1) or real(self, *a))
    assert sup._lets_in([1], [state], [line], 0, None) == admitted
    assert len(steps) < due / 2 if admitted else len(steps) == due


def braking_stops(s, v, u, rng, n):
    """Where n independent runs of braking at the limit from (s, v) stop, executed speeds times 1 + U(-u, u)."""
    s, v = np.full(n, s), np.full(n, v)
    while np.any(v > 0):
        v = np.maximum(v - B * DT, 0.0) * (1 + rng.uniform(-u, u, n))
        s += v * DT
    return s


@pytest.mark.parametrize("sigmas", [1.0, 4.0])
def test_the_spacing_of_two_braking_vehicles_keeps_sigmas_of_their_difference(world, sigmas):
    # a follower placed where the pair's rule just accepts it, both braking under noise at 2 %: at 4 sigmas
    # (the default) the sampled stops keep the spacing in all but a few of 20,000 runs, at 1 sigma they do not
    u = 0.02
    _, ctx = world([("N", "S"), ("N", "E")], noise=u)
    sup = Supervisor(FilterConfig(noise_sigmas=sigmas))
    sup.reset(ctx)
    s_j, v = 60.0, 10.0
    lo, hi = 0.0, s_j
    for _ in range(50):  # the largest follower position the pair's rule accepts
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if sup._pair_clear(mid, v, s_j, v) else (lo, mid)
    per_vehicle = lo + sup._stop_far(v) <= s_j + sup._stop_near(v) - sup.spacing_m
    rng = np.random.default_rng(7)
    n = 20_000
    gap = braking_stops(s_j, v, u, rng, n) - braking_stops(lo, v, u, rng, n)
    short = float(np.mean(gap < sup.spacing_m))
    assert not per_vehicle  # the rule of each vehicle's own spread would have refused it
    if sigmas == 4.0:
        assert short <= 1e-3
    else:
        assert short > 0.05
    assert math.isclose(np.std(gap), math.hypot(brake_spread_m(v, B, DT, u), brake_spread_m(v, B, DT, u)),
                        rel_tol=0.1)


def test_the_largest_speed_that_stops_within_a_room_is_the_largest_and_stops_within_it():
    # the piece found directly, against every piece tried; and by the definition: the speed fits, a
    # little more does not. Rooms at each piece's first speed and a hair either side are the hard ones.
    bd = B * DT
    reach = lambda v: v * DT + stop_distance_m(v, B, DT, 1.0)
    rng = np.random.default_rng(3)
    starts = [reach(m * bd) for m in range(120)]
    rooms = [x + e for x in starts for e in (0.0, 1e-12, -1e-12, 1e-7, -1e-7, 1e-6, -1e-6)]
    rooms += rng.uniform(0.0, 150.0, 5_000).tolist() + [-1e-7, -1e-5]
    for room in rooms:
        v = _max_speed_stopping_within(room, B, DT, 1.0)
        assert v == _pieces_answer(max(room, 0.0), bd, DT, 1.0, range(200)) if room >= -1e-6 else v == -1.0
        if room >= 0.0:
            assert reach(v) <= room + 1e-9
            assert reach(v + 1e-6) > room


def test_filtering_a_controller_sumo_drives_is_refused():
    with pytest.raises(ConfigError, match="nothing to filter"):
        make_controller("sumo-priority+filter")
    assert make_controller("aim+filter").name == "aim+filter"


class BrakeThenAccelerate:
    """An adversary: full braking for 3 s, then full acceleration for 3 s, over and over."""

    name, drives, junction_type = "brake-then-accelerate", True, "priority"

    def reset(self, context):
        self.dt = context.dt_s

    def act(self, obs):
        phase = int(obs.time_s / 3.0 + 1e-9) % 2
        return np.full(len(obs.status_codes), -1.5 if phase == 0 else 1.5)


class AlwaysBrake:
    """An adversary: every vehicle brakes at the limit from its entry on."""

    name, drives, junction_type = "always-brake", True, "priority"

    def reset(self, context):
        pass

    def act(self, obs):
        return np.full(len(obs.status_codes), -1.5)


@pytest.mark.parametrize("vehicles", [3, 5])
def test_a_queue_on_one_arm_behind_a_controller_that_always_brakes_lets_every_entrant_in(make_env, vehicles):
    # all on the east arm, 2 s apart: each vehicle braked to a stop as early as it may would leave the ones
    # still to come too little of the arm; the filter keeps the queue able to let each of them in
    env = make_env("four_way", max_episode_s=30.0)
    scenario = Scenario("four_way", tuple(VehicleSpec(2.0 * k, "E", "WSN"[k % 3], 10.0) for k in range(vehicles)))
    assert run_episode(env, AlwaysBrake(), scenario).metrics["collision"]
    filtered = run_episode(env, SafetyFilter(AlwaysBrake(), FilterConfig(check_invariant=True)), scenario).metrics
    assert not filtered["collision_sumo"] and not filtered["collision_geometric"]
    assert filtered["filter_infeasible"] == 0 and filtered["vehicles_entered"] == vehicles
    assert filtered["stuck"]  # the inner controller never moves them on; the filter only made room


def run_filtered(controller, scenarios, network="four_way", vehicles=5, noise=0.0, flow=False):
    env = EnvConfig(network=network, speed_noise=noise)
    scen = ScenarioConfig(n_vehicles=vehicles)
    if flow:
        env = replace(env, max_in_area=5, admit_until_s=60.0, max_episode_s=180.0, end_on_collision=False,
                      remove_collided=True)
        scen = ScenarioConfig(flow_s=60.0, flow_rate_vps=0.5)
    job = SimulateJob(controller=controller, scenarios=scenarios, env=env, scenario=scen,
                      filter=FilterConfig(check_invariant=True))
    episodes, _ = simulate(job, workers=1, progress=False)
    return episodes


@pytest.mark.parametrize("controller", ["random+filter", "uncoordinated+filter", "aim+filter"])
@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_adversaries_behind_the_filter_never_collide_by_either_check(controller, network):
    ep = run_filtered(controller, 25, network)
    assert not ep["collision"].any() and not ep["collision_sumo"].any() and not ep["collision_geometric"].any()
    assert not ep["stuck"].any() and (ep["vehicles_left"] == 5).all()
    assert ep["max_abs_accel_mps2"].max() <= 1.5 + 1e-6
    assert ep["interventions"].between(0, 1).all() and ep["interventions"].notna().all()


def test_the_unfiltered_adversaries_do_collide_on_the_same_scenarios():
    assert run_filtered("uncoordinated", 25)["collision"].sum() > 0
    assert run_filtered("random", 25)["collision"].sum() > 0


def test_brake_then_accelerate_behind_the_filter_with_more_vehicles_and_noise(monkeypatch):
    from experiments import simulate as sim

    real = sim.make_controller
    made = []

    def make(name, model=None, cfg=FilterConfig(), sections=None):
        if name != "uncoordinated+filter":
            return real(name, model, cfg, sections)
        made.append(SafetyFilter(BrakeThenAccelerate(), cfg))
        return made[-1]

    monkeypatch.setattr(sim, "make_controller", make)
    monkeypatch.setattr(sim, "_CONTROLLERS", {})  # controllers another test made in this process
    for vehicles, noise in ((8, 0.0), (12, 0.0), (5, 0.02)):
        ep = run_filtered("uncoordinated+filter", 8, vehicles=vehicles, noise=noise)
        assert not ep["collision"].any() and not ep["stuck"].any(), (vehicles, noise)
    assert made, "the adversary was not the controller that ran"


def test_continuous_flow_behind_the_filter_serves_everyone_without_a_collision():
    ep = run_filtered("uncoordinated+filter", 2, flow=True)
    assert not ep["collision"].any() and not ep["stuck"].any() and (ep["vehicles_entered"] > 15).all()


def test_without_the_filter_a_collision_in_continuous_flow_removes_its_vehicles_and_the_run_goes_on():
    ep = run_filtered("uncoordinated", 8, flow=True)
    hit = ep[ep["collision"]]
    assert len(hit) and (hit["collisions"] >= 1).all() and not ep["stuck"].any()
    assert (hit["vehicles_entered"] > 5).all() and (hit["length_s"] > 60).all()  # it went on to the end
    assert ep["interventions"].isna().all()


def test_random_is_the_same_run_for_the_same_scenario():
    a = run_filtered("random", 3)
    b = run_filtered("random", 3)
    assert a.equals(b)


@pytest.mark.parametrize("noise, entry_mps, headway_s, warned", [
    (0.02, 10.0, 2.0, None), (0.0, 13.89, 0.6, None), (0.02, 10.0, None, None),
    (0.04, 10.0, 2.0, "validated up to speed noise 0.03; at 0.04"),
    (0.02, 12.0, 2.0, "2 s apart on an arm; with entry_speed_mps 12 filtered"),
    (0.02, 10.0, 1.0, "with min_headway_s 1 filtered controllers may collide"),
    (0.02, 12.0, None, "entry_speed_mps 12"),  # continuous flow: no headway
])
def test_runs_outside_the_validated_settings_are_warned_of(noise, entry_mps, headway_s, warned):
    got = envelope_warning(noise, entry_mps, headway_s)
    assert got is None if warned is None else warned in got
