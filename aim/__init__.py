"""Planners that need no simulator: the tile-reservation manager and the optimal scheduler (to come)."""
