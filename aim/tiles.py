"""The junction box as a grid of square tiles, and which tiles each route's buffered footprint covers.

Coverage is computed once per route: for every tile, the interval of front-bumper positions along the
route during which the footprint (grown by the static buffer) touches that tile. A reservation request
then needs no geometry, only interpolation of those positions in time.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sumo_bridge.geometry import footprint_corners
from sumo_bridge.routes import RoutePath


@dataclass(frozen=True)
class TileGrid:
    """Axis-aligned square tiles covering the junction box."""

    origin_xy_m: np.ndarray
    """(2,) lower-left corner of the grid [m]."""
    tile_m: float
    shape: tuple[int, int]
    """(columns, rows)."""

    @property
    def n_tiles(self) -> int:
        return self.shape[0] * self.shape[1]

    def centres(self) -> np.ndarray:
        """(n_tiles, 2) tile centres, column-major index = col * rows + row [m]."""
        cols, rows = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return self.origin_xy_m + (np.stack([cols.ravel(), rows.ravel()], axis=1) + 0.5) * self.tile_m

    def is_edge(self) -> np.ndarray:
        """(n_tiles,) True for tiles on the border of the grid (read-only: one array per grid)."""
        return self._edge

    @cached_property
    def _edge(self) -> np.ndarray:
        cols, rows = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        edge = ((cols == 0) | (rows == 0) | (cols == self.shape[0] - 1) | (rows == self.shape[1] - 1)).ravel()
        edge.flags.writeable = False
        return edge


def grid_for_routes(routes: list[RoutePath], tile_m: float, width_m: float) -> TileGrid:
    """The smallest grid of `tile_m` tiles around every route's path through the junction box."""
    pts = []
    for r in routes:
        inside = (r.points_s_m >= r.box_entry_m - 1e-9) & (r.points_s_m <= r.box_exit_m + 1e-9)
        pts.append(r.points_xy_m[inside])
    pts = np.concatenate(pts)
    lo, hi = pts.min(axis=0) - width_m / 2, pts.max(axis=0) + width_m / 2
    shape = tuple(int(k) for k in np.ceil((hi - lo) / tile_m - 1e-9))
    centre = (lo + hi) / 2
    origin = centre - np.asarray(shape) * tile_m / 2
    return TileGrid(origin, tile_m, (shape[0], shape[1]))


def _rect_hits_tiles(corners: np.ndarray, grid: TileGrid) -> np.ndarray:
    """(n_tiles,) whether a rectangle (4, 2) overlaps each tile (separating axes)."""
    centres = grid.centres()
    half = grid.tile_m / 2
    hit = (corners[:, 0].min() <= centres[:, 0] + half) & (corners[:, 0].max() >= centres[:, 0] - half)
    hit &= (corners[:, 1].min() <= centres[:, 1] + half) & (corners[:, 1].max() >= centres[:, 1] - half)
    for k in range(2):
        edge = corners[k + 1] - corners[k]
        axis = np.array([-edge[1], edge[0]]) / np.hypot(*edge)
        proj = corners @ axis
        c = centres @ axis
        r = half * (abs(axis[0]) + abs(axis[1]))
        hit &= (proj.min() <= c + r) & (proj.max() >= c - r)
    return hit


@dataclass(frozen=True)
class RouteCoverage:
    """For one route: tile k is touched while the front bumper is in [s_in_m[k], s_out_m[k]]."""

    tiles: np.ndarray
    """(m,) tile indices (a tile touched in two separate stretches appears twice)."""
    s_in_m: np.ndarray
    s_out_m: np.ndarray
    first_s_m: float
    """Front position at which the footprint first touches the grid [m]."""
    last_s_m: float
    """Front position after which it touches no tile [m]."""


def route_coverage(route: RoutePath, grid: TileGrid, length_m: float, width_m: float, buffer_m: float,
                   sample_m: float = 0.05) -> RouteCoverage:
    """Sample the buffered footprint along the route every `sample_m` and record each tile's stretches.

    Each stretch is widened by one sample on both sides, so a tile touched between two samples is
    still inside its interval.
    """
    start = route.box_entry_m - buffer_m - grid.tile_m
    stop = min(route.box_exit_m + length_m + buffer_m + grid.tile_m, route.length_m)
    s = np.arange(start, stop + sample_m, sample_m)
    front = route.xy_at(s)
    back = route.xy_at(s - length_m)
    d = front - back
    angle = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    corners = footprint_corners(front, angle, length_m, width_m, buffer_m)
    hits = np.stack([_rect_hits_tiles(c, grid) for c in corners])  # (samples, tiles)
    tiles, s_in, s_out = [], [], []
    for tile in np.flatnonzero(hits.any(axis=0)):
        col = np.r_[False, hits[:, tile], False].astype(np.int8)
        starts = np.flatnonzero(np.diff(col) == 1)
        ends = np.flatnonzero(np.diff(col) == -1) - 1
        for a, b in zip(starts, ends):
            tiles.append(tile)
            s_in.append(s[a] - sample_m)
            s_out.append(s[b] + sample_m)
    s_in, s_out = np.asarray(s_in), np.asarray(s_out)
    return RouteCoverage(np.asarray(tiles, dtype=np.int64), s_in, s_out, float(s_in.min()), float(s_out.max()))


_NETWORK_COVERAGE: dict[tuple, tuple[TileGrid, dict[tuple[str, str], RouteCoverage]]] = {}


def network_coverage(network: str, routes: list[RoutePath], tile_m: float, length_m: float, width_m: float,
                     buffer_m: float, sample_m: float) -> tuple[TileGrid, dict[tuple[str, str], RouteCoverage]]:
    """The grid over every route of a network and each route's coverage, by (origin, destination arm).
    A pure function of the routes' shape and the settings, so it is computed once per process (a tenth
    of a second per net) and shared by AIM and the safety filter, and by every copy of a tiled net."""
    key = (network, tile_m, length_m, width_m, buffer_m, sample_m,
           tuple((r.origin, r.destination, r.length_m) for r in routes))
    if key not in _NETWORK_COVERAGE:
        grid = grid_for_routes(list(routes), tile_m, width_m)
        cover = {(r.origin, r.destination): route_coverage(r, grid, length_m, width_m, buffer_m, sample_m)
                 for r in routes}
        _NETWORK_COVERAGE[key] = (grid, cover)
    return _NETWORK_COVERAGE[key]
