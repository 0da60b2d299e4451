from __future__ import annotations

import numpy as np
import pytest

from sumo_bridge.geometry import (
    candidate_pairs,
    footprint_corners,
    overlapping_pairs,
    rectangle_distance,
    rectangles_overlap,
)

L, W = 5.0, 1.8


def test_corners_follow_sumo_conventions():
    # Heading east (90 deg clockwise from north): the body extends west of the front bumper.
    c = footprint_corners(np.array([[10.0, 0.0]]), np.array([90.0]), L, W)[0]
    assert np.allclose(sorted(c[:, 0]), [5.0, 5.0, 10.0, 10.0])
    assert np.allclose(sorted(c[:, 1]), [-0.9, -0.9, 0.9, 0.9])


def test_crossing_rectangles_overlap_and_separated_do_not():
    crossing = footprint_corners(np.array([[0.0, 2.0], [2.0, 0.0]]), np.array([0.0, 90.0]), L, W)
    assert overlapping_pairs(crossing) == [(0, 1)]
    apart = footprint_corners(np.array([[0.0, 0.0], [0.0, 20.0]]), np.array([0.0, 0.0]), L, W)
    assert overlapping_pairs(apart) == []


def test_parallel_distance_is_the_gap():
    a, b = footprint_corners(np.array([[0.0, 0.0], [2.8, 0.0]]), np.array([0.0, 0.0]), L, W)
    assert abs(rectangle_distance(a, b) - 1.0) < 1e-9
    c = footprint_corners(np.array([[1.0, 0.0]]), np.array([0.0]), L, W)[0]
    assert rectangle_distance(a, c) == 0.0


def test_plain_python_test_agrees_with_numpy_and_prefilter_misses_nothing():
    rng = np.random.default_rng(3)
    for _ in range(3000):
        front = rng.uniform(-8, 8, size=(2, 2))
        angle = rng.uniform(0, 360, size=2)
        numpy_hit = bool(overlapping_pairs(footprint_corners(front, angle, L, W)))
        py_hit = rectangles_overlap((*front[0], angle[0]), (*front[1], angle[1]), L, W)
        assert numpy_hit == py_hit
        pairs, slack = candidate_pairs([0, 1], list(front[:, 0]), list(front[:, 1]), L, W)
        if numpy_hit:
            assert pairs == [(0, 1)]
        else:
            assert pairs == [(0, 1)] or slack == pytest.approx(np.linalg.norm(front[0] - front[1]) - 2 * np.hypot(L, W / 2))


def test_rectangles_touching_corner_to_corner_count_and_a_hair_apart_do_not():
    # Both head north; b's rear-left corner is a's front-right corner, so their centres are exactly
    # the two half-diagonals apart: the bound below which the plain test looks at a pair at all.
    a = (0.0, 0.0, 0.0)
    assert rectangles_overlap(a, (W, L, 0.0), L, W)
    assert not rectangles_overlap(a, (W + 1e-6, L, 0.0), L, W)
    assert not rectangles_overlap(a, (W, L + 1e-6, 0.0), L, W)
    # a follower a gap behind its leader, the case the centre test settles most often
    assert not rectangles_overlap((0.0, 0.0, 90.0), (-L - 0.5, 0.0, 90.0), L, W)
    assert rectangles_overlap((0.0, 0.0, 90.0), (-L, 0.0, 90.0), L, W)
