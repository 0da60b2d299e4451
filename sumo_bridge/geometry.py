"""Vehicle footprints as oriented rectangles, in pure numpy.

Positions are SUMO's: the front bumper's centre, and the angle of travel in degrees clockwise from
north, so the unit heading vector is (sin a, cos a).
"""
from __future__ import annotations

import math

import numpy as np


def heading_vectors(angle_deg: np.ndarray) -> np.ndarray:
    """Unit heading vectors (..., 2) from SUMO angles (degrees clockwise from north)."""
    a = np.radians(np.asarray(angle_deg, dtype=float))
    return np.stack([np.sin(a), np.cos(a)], axis=-1)


def footprint_corners(front_xy_m: np.ndarray, angle_deg: np.ndarray, length_m: np.ndarray | float,
                      width_m: np.ndarray | float, buffer_m: float = 0.0) -> np.ndarray:
    """Corners (n, 4, 2) of each vehicle's rectangle, grown by `buffer_m` on every side [m]."""
    front = np.atleast_2d(np.asarray(front_xy_m, dtype=float))
    h = np.atleast_2d(heading_vectors(angle_deg))
    n = np.stack([h[:, 1], -h[:, 0]], axis=-1)  # right-hand normal
    length = np.broadcast_to(np.asarray(length_m, dtype=float), front.shape[:1])[:, None]
    half_w = np.broadcast_to(np.asarray(width_m, dtype=float), front.shape[:1])[:, None] / 2 + buffer_m
    nose = front + h * buffer_m
    tail = front - h * (length + buffer_m)
    return np.stack([nose + n * half_w, nose - n * half_w, tail - n * half_w, tail + n * half_w], axis=1)


def _separated(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For pairs of convex quads a, b (m, 4, 2): True where some edge normal separates them (SAT)."""
    sep = np.zeros(a.shape[0], dtype=bool)
    for poly in (a, b):
        for k in range(2):  # a rectangle has two distinct edge directions
            edge = poly[:, k + 1] - poly[:, k]
            axis = np.stack([-edge[:, 1], edge[:, 0]], axis=-1)
            pa = np.einsum("mij,mj->mi", a, axis)
            pb = np.einsum("mij,mj->mi", b, axis)
            sep |= (pa.max(axis=1) < pb.min(axis=1)) | (pb.max(axis=1) < pa.min(axis=1))
    return sep


def overlapping_pairs(corners: np.ndarray) -> list[tuple[int, int]]:
    """Index pairs (i < j) of rectangles (n, 4, 2) that overlap or touch."""
    n = corners.shape[0]
    if n < 2:
        return []
    i, j = np.triu_indices(n, k=1)
    centre = corners.mean(axis=1)
    radius = np.linalg.norm(corners[:, 0] - centre, axis=1)
    # Cheap pre-check: circumscribed circles that do not meet cannot hold overlapping rectangles.
    near = np.linalg.norm(centre[i] - centre[j], axis=1) <= radius[i] + radius[j]
    i, j = i[near], j[near]
    if i.size == 0:
        return []
    hit = ~_separated(corners[i], corners[j])
    return [(int(a), int(b)) for a, b in zip(i[hit], j[hit])]


def _point_segment_distance(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    d = s1 - s0
    t = np.clip(np.sum((p - s0) * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (s0 + t[..., None] * d), axis=-1)


def rectangle_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two rectangles (4, 2); 0 when they overlap [m]."""
    if overlapping_pairs(np.stack([a, b])):
        return 0.0
    best = np.inf
    for p, q in ((a, b), (b, a)):
        seg0, seg1 = q, np.roll(q, -1, axis=0)
        for corner in p:
            best = min(best, float(_point_segment_distance(corner[None], seg0, seg1).min()))
    return best


def candidate_pairs(indices: list[int], front_x_m: list[float], front_y_m: list[float], length_m: float,
                    width_m: float) -> tuple[list[tuple[int, int]], float]:
    """Pairs of `indices` whose front bumpers are close enough for their rectangles to touch, and the
    smallest amount by which any other pair's distance exceeds that reach [m] (inf if none).

    Every point of a rectangle lies within hypot(length, width/2) of its front bumper, so fronts further
    apart than twice that cannot overlap. Pure Python: cheaper than numpy for a dozen vehicles.
    """
    reach = 2.0 * math.sqrt(length_m * length_m + width_m * width_m / 4)
    fronts = [complex(front_x_m[i], front_y_m[i]) for i in indices]  # abs() of a difference: one call
    out, nearest = [], math.inf
    n = len(fronts)
    for a in range(n - 1):
        za = fronts[a]
        for b in range(a + 1, n):
            d = abs(za - fronts[b])
            if d <= reach:
                out.append((indices[a], indices[b]))
            elif d < nearest:
                nearest = d
    return out, nearest - reach


def _corners_py(x: float, y: float, hx: float, hy: float, length_m: float,
                width_m: float) -> list[tuple[float, float]]:
    """Corners of the rectangle whose front bumper is at (x, y), heading (hx, hy)."""
    nx, ny = hy * width_m / 2, -hx * width_m / 2
    tx, ty = x - hx * length_m, y - hy * length_m
    return [(x + nx, y + ny), (x - nx, y - ny), (tx - nx, ty - ny), (tx + nx, ty + ny)]


def rectangles_overlap(a: tuple[float, float, float], b: tuple[float, float, float], length_m: float,
                       width_m: float) -> bool:
    """Whether two vehicles' rectangles, given as (front x, front y, SUMO angle), overlap or touch.

    The same separating-axis test as `overlapping_pairs`, in plain Python for one pair on the hot path;
    first, rectangles whose centres are further apart than the two half-diagonals cannot meet, which
    settles most pairs, such as a follower a gap behind its leader.
    """
    ra, rb = math.radians(a[2]), math.radians(b[2])
    hax, hay, hbx, hby = math.sin(ra), math.cos(ra), math.sin(rb), math.cos(rb)
    half = length_m / 2
    dx = (a[0] - hax * half) - (b[0] - hbx * half)
    dy = (a[1] - hay * half) - (b[1] - hby * half)
    if dx * dx + dy * dy > length_m * length_m + width_m * width_m + 1e-9:
        return False
    ca = _corners_py(a[0], a[1], hax, hay, length_m, width_m)
    cb = _corners_py(b[0], b[1], hbx, hby, length_m, width_m)
    for poly in (ca, cb):
        for k in range(2):
            ex, ey = poly[k + 1][0] - poly[k][0], poly[k + 1][1] - poly[k][1]
            pa = [ey * -px + ex * py for px, py in ca]
            pb = [ey * -px + ex * py for px, py in cb]
            if max(pa) < min(pb) or max(pb) < min(pa):
                return False
    return True
