"""Route centre lines read from a built net, as plain arrays for planners that never run SUMO.

A route is approach lane, internal lane(s) across the junction, exit lane. Distances along it are in
SUMO's lane-length metric: a vehicle at lane position p on lane k is at `lane_start_m[k] + p`, and its
xy position is interpolated on the lane's shape scaled to the lane's length, as SUMO does.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from networks import NETWORKS
from sumo_bridge.errors import NetworkError


@dataclass(frozen=True)
class RoutePath:
    """Centre line of one route; positions are those of a vehicle's front bumper."""

    route_id: str
    origin: str
    destination: str
    edges: tuple[str, str]
    lanes: tuple[str, ...]
    lane_start_m: np.ndarray
    """(L,) distance along the route where each lane begins [m]."""
    points_s_m: np.ndarray
    """(P,) distance along the route of each polyline point [m]."""
    points_xy_m: np.ndarray
    """(P, 2) polyline points [m]."""
    length_m: float
    """Route length from the start of the approach lane to the end of the exit lane [m]."""
    box_entry_m: float
    """Distance at which the junction box begins (end of the approach lane) [m]."""
    box_exit_m: float
    """Distance at which the junction box ends (start of the exit lane) [m]."""

    @property
    def destination_xy_m(self) -> np.ndarray:
        """End point of the route [m]."""
        return self.points_xy_m[-1]

    def xy_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """Positions (..., 2) at distances `s_m` along the route, clamped to its ends [m]."""
        s = np.clip(np.asarray(s_m, dtype=float), 0.0, self.length_m)
        x = np.interp(s, self.points_s_m, self.points_xy_m[:, 0])
        y = np.interp(s, self.points_s_m, self.points_xy_m[:, 1])
        return np.stack([x, y], axis=-1)

    def angle_deg_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """Direction of travel at `s_m`, SUMO's convention: degrees clockwise from north."""
        s = np.clip(np.asarray(s_m, dtype=float), 0.0, self.length_m)
        seg = np.clip(np.searchsorted(self.points_s_m, s, side="right") - 1, 0, len(self.points_s_m) - 2)
        d = self.points_xy_m[seg + 1] - self.points_xy_m[seg]
        return np.degrees(np.arctan2(d[..., 0], d[..., 1])) % 360.0


def route_id(origin: str, destination: str) -> str:
    return f"{origin}_to_{destination}"


def _lane_chain(net, from_edge: str, to_edge: str) -> list:
    """Lanes from the approach lane through the internal lanes to the exit lane."""
    conns = net.getEdge(from_edge).getOutgoing().get(net.getEdge(to_edge), [])
    if not conns:
        raise NetworkError(f"the net has no connection {from_edge} -> {to_edge}")
    conn = conns[0]
    chain = [conn.getFromLane()]
    via = conn.getViaLaneID()
    while via:
        lane = net.getLane(via)
        chain.append(lane)
        nxt = [c for c in lane.getOutgoing() if c.getToLane().getEdge().getID() == to_edge]
        via = nxt[0].getViaLaneID() if nxt else ""
    chain.append(conn.getToLane())
    return chain


def _route_path(net, network: str, origin: str, destination: str, prefix: str) -> RoutePath:
    spec = NETWORKS[network]
    lanes = _lane_chain(net, prefix + spec.incoming_edge(origin), prefix + spec.outgoing_edge(destination))
    starts, pts_s, pts_xy = [], [], []
    offset = 0.0
    for lane in lanes:
        shape = np.asarray(lane.getShape(), dtype=float)
        seg = np.r_[0.0, np.cumsum(np.hypot(*np.diff(shape, axis=0).T))]
        scale = lane.getLength() / seg[-1] if seg[-1] > 0 else 0.0
        first = 1 if pts_s else 0
        starts.append(offset)
        pts_s.extend(offset + seg[first:] * scale)
        pts_xy.extend(shape[first:])
        offset += lane.getLength()
    return RoutePath(
        route_id=prefix + route_id(origin, destination), origin=origin, destination=destination,
        edges=(prefix + spec.incoming_edge(origin), prefix + spec.outgoing_edge(destination)),
        lanes=tuple(lane.getID() for lane in lanes), lane_start_m=np.asarray(starts),
        points_s_m=np.asarray(pts_s), points_xy_m=np.asarray(pts_xy), length_m=float(offset),
        box_entry_m=float(starts[1]), box_exit_m=float(starts[-1]),
    )


@functools.lru_cache(maxsize=4)
def _read_net(path: str, mtime_ns: int, size: int):
    """A parsed net, kept for the envs of the other copies of a tiled net (parsing it for one copy costs
    as much as parsing the whole file): keyed by the file's path, time and size."""
    import sumolib  # only sumo_bridge reads nets

    return sumolib.net.readNet(path, withInternal=True)


def check_arms(net_path: Path, network: str) -> None:
    """A user's net must have the network's arms, no more and no fewer (incoming edges `A_in`): run as
    another network, its rows would carry that network's name."""
    arms = set(NETWORKS[network].arms)
    try:
        st = Path(net_path).stat()
        net = _read_net(str(Path(net_path).resolve()), st.st_mtime_ns, st.st_size)
        found = {e.getID()[:-3] for e in net.getEdges() if e.getID().endswith("_in")}
    except Exception:  # unreadable: SUMO's own start says why, in one line
        return
    if found != arms:
        raise NetworkError(f"net file {net_path} has arms {', '.join(sorted(found)) or 'none'}; network {network} has "
                           f"{', '.join(sorted(arms))}: pass the network the net was built for")


def load_routes(net_path: Path, network: str, prefix: str = "") -> dict[str, RoutePath]:
    """Every route (origin arm to a different destination arm) of a built net, by route id without the
    prefix; `prefix` picks one copy of a tiled net (its routes' ids and edges carry it)."""
    if not Path(net_path).is_file():
        raise NetworkError(f"net file not found: {net_path}")
    try:
        st = Path(net_path).stat()
        net = _read_net(str(Path(net_path).resolve()), st.st_mtime_ns, st.st_size)
        arms = NETWORKS[network].arms
        return {route_id(o, d): _route_path(net, network, o, d, prefix) for o in arms for d in arms if o != d}
    except NetworkError:
        raise
    except Exception as exc:  # sumolib raises SAX and key errors for a net it cannot read
        raise NetworkError(f"cannot read routes of {network} from {net_path}: {exc}") from exc
