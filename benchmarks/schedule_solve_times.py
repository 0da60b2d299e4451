"""Optimal-schedule solve times: enumeration against the HiGHS MILP, for 5, 8 and 12 vehicles.

Usage: python benchmarks/schedule_solve_times.py [--scenarios N]

Each row solves the same N 4-way test scenarios; enumeration only where it is tractable (n <= 6).
"""
from __future__ import annotations

import argparse
import statistics

from aim.schedule import Kinematics, ScheduleConfig, build_problem, conflict_stretches, solve_enumerate, solve_milp
from aim.schedule import vehicle_model
from sumo_bridge.netbuild import net_file
from sumo_bridge.routes import load_routes, route_id
from sumo_bridge.scenarios import ScenarioConfig, make_scenario


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scenarios", type=int, default=20)
    args = p.parse_args()
    k, cfg = Kinematics(0.1, 13.89, 1.5, 5.0, 1.8), ScheduleConfig()
    routes = load_routes(net_file("four_way"), "four_way")
    stretches = conflict_stretches(list(routes.values()), k, cfg.tile_m)
    print(f"{'vehicles':>8} {'solver':>10} {'median s':>10} {'max s':>10} {'mean delay s':>13}")
    for n in (5, 8, 12):
        problems = []
        for i in range(args.scenarios):
            sc = make_scenario("four_way", ScenarioConfig(n_vehicles=n), "test", 0, i)
            models = [vehicle_model(routes[route_id(v.origin, v.destination)], v.entry_time_s, 5.1,
                                    v.entry_speed_mps, k, cfg.stop_margin_m) for v in sc.vehicles]
            problems.append(build_problem(models, stretches, k, cfg))
        solvers = [("enumerate", solve_enumerate)] if n <= 6 else []
        for name, fn in solvers + [("milp", solve_milp)]:
            runs = [fn(pr) for pr in problems]
            times = [r.solve_time_s for r in runs]
            delay = statistics.mean(r.total_delay_s / n for r in runs)
            print(f"{n:>8} {name:>10} {statistics.median(times):>10.4f} {max(times):>10.4f} {delay:>13.3f}")


if __name__ == "__main__":
    main()
