"""The libsumo simulation of this process: start it once, reuse it for every episode.

libsumo runs one simulation per process, so parallel work means worker processes, each with one
`SumoSession`. A session adds each episode's vehicles to the running simulation, which is much
cheaper than loading a fresh one per episode (docs/performance.md). Everything returned is plain data.
"""
from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

from sumo_bridge.errors import InsertionError, SumoStartError
from sumo_bridge.sumo_home import binary, export_sumo_home

export_sumo_home()
import libsumo  # noqa: E402  (SUMO_HOME must be set first)

from libsumo import _libsumo  # noqa: E402

VEHICLE_TYPE = "intersect_car"
"""Every vehicle's type: commanded vehicles and, with no driver imperfection, SUMO's drivers alike."""
HUMAN_TYPE = "intersect_human"
"""The type of human-driven vehicles with driver imperfection (sigma > 0); otherwise the same."""
INSERT_OFFSET_M = 0.1
"""With departPos=base SUMO puts an inserted vehicle's front this far beyond its length from the lane's
start (measured with SUMO 1.28: 5.1 m for a 5 m car); a test checks it."""

# The per-step getters and setters, bound to libsumo's compiled module: its Python wrappers add a
# function frame per call, which for 5 vehicles x 5 calls a step was a sixth of the step's cost.
_get_position, _get_speed = _libsumo.vehicle_getPosition, _libsumo.vehicle_getSpeed
_get_angle, _get_distance = _libsumo.vehicle_getAngle, _libsumo.vehicle_getDistance
_set_speed = _libsumo.vehicle_setSpeed
_departed, _arrived = _libsumo.simulation_getDepartedIDList, _libsumo.simulation_getArrivedIDList
_collisions = _libsumo.simulation_getCollisions
_step = _libsumo.simulation_step
"""The compiled step, without libsumo's wrapper that also runs step listeners (the suite adds none)."""


@dataclass(frozen=True)
class VehicleType:
    """The one vehicle type of every scenario."""

    length_m: float = 5.0
    width_m: float = 1.8
    min_gap_m: float = 2.5
    """Gap SUMO's own driver model keeps to a leader [m]; not a collision threshold."""
    max_speed_mps: float = 13.89
    accel_mps2: float = 1.5
    decel_mps2: float = 1.5
    emergency_decel_mps2: float = 4.5
    """Hardest braking SUMO's own driver model may use in an emergency [m/s^2]."""


StepEvents = tuple[tuple[str, ...], tuple[str, ...], tuple[tuple[str, str], ...]]
"""What one step did: ids that departed, ids that arrived, (collider, victim) pairs."""

Reading = tuple[tuple[float, float], float, float, float]
"""One vehicle after a step: front-bumper (x, y) [m], speed [m/s], angle (degrees clockwise from north,
the direction from back to front bumper), odometer (distance driven since insertion) [m]."""


def sumo_command(net_path: Path, dt_s: float, check_collisions: bool) -> list[str]:
    cmd = [str(binary("sumo")), "-n", str(net_path), "--step-length", repr(dt_s),
           "--no-step-log", "--no-warnings", "--duration-log.disable", "--seed", "0",
           "--time-to-teleport", "-1",
           # Vehicles enter exactly when and where the scenario says; safety is judged by the collision checks.
           "--insertion-checks", "none", "--collision.action", "warn", "--collision.mingap-factor", "0"]
    if check_collisions:
        cmd += ["--collision.check-junctions", "true"]
    return cmd


_READ_BEFORE: set[tuple] = set()
"""Nets (path, size, modification time, command) the `sumo` binary has read in this process: a switch
back to one skips the binary's start, which costs ten times the load itself."""


def _preflight(cmd: list[str]) -> None:
    """Load the net once in the `sumo` binary: libsumo crashes the whole process on a net it cannot read."""
    stat = Path(cmd[2]).stat()
    key = (cmd[2], stat.st_size, stat.st_mtime_ns, tuple(cmd))
    if key in _READ_BEFORE:
        return
    done = subprocess.run([*cmd, "--end", "0"], capture_output=True, text=True)
    if done.returncode != 0:
        lines = [ln.strip() for ln in (done.stderr + done.stdout).splitlines() if ln.strip().startswith("Error")]
        rc = done.returncode
        detail = lines[0] if lines else (f"it crashed reading the net (signal {-rc})" if rc < 0 else f"exit status {rc}")
        raise SumoStartError(f"SUMO could not start on {cmd[2]}: {detail}")
    _READ_BEFORE.add(key)


_HOLDER: list[SumoSession] = []
"""The session whose net this process's libsumo simulation runs (libsumo holds one per process): a
cache of environments asks `SumoSession.is_current` before reusing one, since another part of the
program may have loaded another net since."""


def _start(cmd: list[str]) -> None:
    """Start libsumo, or load the new net into the process's running simulation."""
    _preflight(cmd)
    try:
        if libsumo.simulation.isLoaded():
            libsumo.simulation.load(cmd[1:])
        else:
            libsumo.start(cmd)
    except Exception as exc:  # libsumo raises its own exception types, not all of them exported
        raise SumoStartError(f"SUMO could not start on {cmd[2]}: {exc}") from exc


class SumoSession:
    """The process's libsumo simulation on one net."""

    def __init__(self, net_path: Path, dt_s: float, vtype: VehicleType = VehicleType(),
                 check_collisions: bool = True) -> None:
        if not Path(net_path).is_file():
            raise SumoStartError(f"net file not found: {net_path}")
        self.net_path = Path(net_path)
        self.dt_s = dt_s
        self.vtype = vtype
        self._command = sumo_command(self.net_path, dt_s, check_collisions)
        _start(self._command)
        _HOLDER[:] = [self]
        self._define_vehicle_type()
        self._routes: dict[str, tuple[str, ...]] = {}
        self._human_sigma = 0.0

    @property
    def is_current(self) -> bool:
        """Whether the process's simulation still runs this session's net."""
        return bool(_HOLDER) and _HOLDER[0] is self

    def _define_vehicle_type(self) -> None:
        v, t = libsumo.vehicletype, self.vtype
        v.copy("DEFAULT_VEHTYPE", VEHICLE_TYPE)
        v.setLength(VEHICLE_TYPE, t.length_m)
        v.setWidth(VEHICLE_TYPE, t.width_m)
        v.setMinGap(VEHICLE_TYPE, t.min_gap_m)
        v.setMaxSpeed(VEHICLE_TYPE, t.max_speed_mps)
        v.setAccel(VEHICLE_TYPE, t.accel_mps2)
        v.setDecel(VEHICLE_TYPE, t.decel_mps2)
        v.setEmergencyDecel(VEHICLE_TYPE, t.emergency_decel_mps2)
        v.setImperfection(VEHICLE_TYPE, 0.0)
        v.setSpeedFactor(VEHICLE_TYPE, 1.0)
        v.setSpeedDeviation(VEHICLE_TYPE, 0.0)

    @property
    def step_index(self) -> int:
        """Steps simulated so far."""
        return int(round(libsumo.simulation.getTime() / self.dt_s))

    def add_route(self, route_id: str, edges: tuple[str, ...]) -> None:
        if route_id not in self._routes:
            libsumo.route.add(route_id, list(edges))
            self._routes[route_id] = tuple(edges)

    def add_vehicle(self, vehicle_id: str, route_id: str, depart_step: int, speed_mps: float,
                    human_sigma: float = 0.0) -> None:
        """Schedule a vehicle to enter at the start of its route, back bumper on the lane's start; with
        `human_sigma` > 0 as a human driver of that imperfection (only one per simulation load)."""
        vtype = VEHICLE_TYPE
        if human_sigma > 0:
            self._human_type(human_sigma)
            vtype = HUMAN_TYPE
        try:
            libsumo.vehicle.add(vehicle_id, route_id, typeID=vtype, depart=repr(depart_step * self.dt_s),
                                departLane="first", departPos="base", departSpeed=repr(float(speed_mps)))
        except libsumo.TraCIException as exc:  # e.g. an entry speed above the lane's limit on a user's net
            raise InsertionError(f"SUMO refused vehicle {vehicle_id} on route {route_id}: {exc}") from None

    def _human_type(self, sigma: float) -> None:
        if self._human_sigma == sigma:
            return
        if self._human_sigma > 0:
            raise ValueError(f"this load's human drivers have sigma {self._human_sigma}, not {sigma}")
        libsumo.vehicletype.copy(VEHICLE_TYPE, HUMAN_TYPE)
        libsumo.vehicletype.setImperfection(HUMAN_TYPE, sigma)
        self._human_sigma = sigma

    def take_control(self, vehicle_id: str) -> None:
        """Hand the vehicle's speed to the caller: no SUMO safety checks, no lane changes."""
        libsumo.vehicle.setSpeedMode(vehicle_id, 0)
        libsumo.vehicle.setLaneChangeMode(vehicle_id, 0)

    def ignore_at_junctions(self, vehicle_id: str, foe_ids: list[str]) -> None:
        """Let SUMO's driver of the vehicle pass the junction without yielding to these foes (it still
        follows any vehicle ahead of it on its lane)."""
        libsumo.vehicle.setParameter(vehicle_id, "junctionModel.ignoreIDs", " ".join(foe_ids))

    set_speed = staticmethod(_set_speed)
    """set_speed(id, v): one vehicle's speed for the next step, >= 0 (a negative one hands the vehicle back
    to SUMO). The compiled call itself: the env's step makes it for every vehicle."""
    readers = (_get_position, _get_speed, _get_angle, _get_distance)
    """position(id, False), speed(id), angle(id), odometer(id) of a vehicle after the last step (`Reading`):
    the compiled getters themselves, which the env's step calls for every vehicle (plain getters are
    cheaper than subscriptions here)."""

    def step(self) -> StepEvents:
        _step(0.0)
        collisions = _collisions()
        return (_departed(), _arrived(), tuple((c.collider, c.victim) for c in collisions) if collisions else ())

    def lane_position(self, vehicle_id: str) -> tuple[str, float]:
        """Lane id and front-bumper position on it [m]."""
        return libsumo.vehicle.getLaneID(vehicle_id), libsumo.vehicle.getLanePosition(vehicle_id)

    def pending(self) -> tuple[str, ...]:
        """Vehicles whose depart time has come but that SUMO has not inserted."""
        return tuple(libsumo.simulation.getPendingVehicles())

    def remove(self, vehicle_id: str) -> None:
        """Take a vehicle out of the simulation, whether it is driving or still waiting to depart."""
        try:
            libsumo.vehicle.remove(vehicle_id)
        except libsumo.TraCIException:  # it has already left
            pass

    def clear(self) -> None:
        """Remove every vehicle, running or not yet departed, so the next episode starts on an empty net."""
        if libsumo.simulation.getMinExpectedNumber() == 0:
            return
        for vid in sorted(set(libsumo.vehicle.getIDList()) | set(libsumo.vehicle.getLoadedIDList())):
            self.remove(vid)
        libsumo.simulation.clearPending()
        libsumo.simulationStep()

    def reload(self, seed: int = 0) -> None:
        """Reload the net: time 0, fresh random number generators (seeded with `seed`) and signals, no
        vehicles.

        SUMO's own driver and junction models carry state across episodes that even `loadState`
        keeps (the same scenario repeated gives other lengths; docs/design.md), so an episode they
        drive, wholly or in part, starts from a fresh load.
        Episodes driven from Python alone need only `clear`.
        """
        cmd = self._command[1:]
        if seed:
            k = cmd.index("--seed")
            cmd = [*cmd[:k + 1], str(seed), *cmd[k + 2:]]
        libsumo.simulation.load(cmd)
        self._human_sigma = 0.0
        self._define_vehicle_type()
        for route_id, edges in self._routes.items():
            libsumo.route.add(route_id, list(edges))

    def run_free(self) -> int:
        """Step until no vehicle is running or scheduled, with no per-step Python work; returns steps."""
        steps, expected = 0, _libsumo.simulation_getMinExpectedNumber
        while expected() > 0:
            _step(0.0)
            steps += 1
        return steps
