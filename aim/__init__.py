"""Planners that need no simulator: the tile-reservation manager (AIM) and the optimal scheduler.

Nothing here imports SUMO; routes arrive as `sumo_bridge.routes.RoutePath` arrays.
"""
