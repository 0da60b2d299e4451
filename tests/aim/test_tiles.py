"""Tile grid and route coverage, pure geometry: no SUMO."""
from __future__ import annotations

import numpy as np

from aim.tiles import TileGrid, _rect_hits_tiles, route_coverage
from sumo_bridge.geometry import footprint_corners
from sumo_bridge.routes import RoutePath


def straight_route() -> RoutePath:
    """West to east along y = -1.6 through a box spanning x in [-7.2, 7.2]."""
    pts = np.array([[-100.0, -1.6], [-7.2, -1.6], [7.2, -1.6], [100.0, -1.6]])
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    return RoutePath("W_to_E", "W", "E", ("W_in", "E_out"), ("W_in_0", ":C_0_0", "E_out_0"),
                     np.array([0.0, 92.8, 107.2]), s, pts, 200.0, 92.8, 107.2)


GRID = TileGrid(np.array([-8.0, -8.0]), 1.0, (16, 16))


def test_a_rectangle_touches_exactly_the_tiles_it_overlaps():
    corners = footprint_corners(np.array([[0.5, 0.4]]), np.array([90.0]), 2.0, 1.0)[0]  # x [-1.5, 0.5], y [-0.1, 0.9]
    hit = _rect_hits_tiles(corners, GRID).reshape(16, 16)
    cols, rows = np.nonzero(hit)
    assert set(cols) == {6, 7, 8} and set(rows) == {7, 8}  # x tiles [-2,-1],[-1,0],[0,1]; y [-1,0],[0,1]


def test_straight_route_coverage_spans_the_box_with_the_footprint():
    cov = route_coverage(straight_route(), GRID, length_m=5.0, width_m=1.8, buffer_m=0.25)
    # Rows touched: y from -1.6 - 1.15 to -1.6 + 1.15, i.e. tiles y in [-3, 0) -> rows 5, 6, 7.
    rows = set((cov.tiles % 16).tolist())
    assert rows == {5, 6, 7}
    # The front first reaches the grid's west edge (x = -8) less the buffer, and the rear leaves x = 8.
    assert abs(cov.first_s_m - (100 - 8.0 - 0.25)) < 0.11
    assert abs(cov.last_s_m - (100 + 8.0 + 5.0 + 0.25)) < 0.11
    # Tile column c (x in [c - 8, c - 7]) is touched while the front is within [x_lo - 0.25, x_hi + 5.25].
    for tile, s_in, s_out in zip(cov.tiles, cov.s_in_m, cov.s_out_m):
        x_lo = tile // 16 - 8.0
        assert abs(s_in - (100 + x_lo - 0.25)) < 0.11 and abs(s_out - (100 + x_lo + 1 + 5.25)) < 0.11
