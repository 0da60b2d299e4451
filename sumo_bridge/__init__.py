"""The floor of the suite: the only package that talks to SUMO.

Importing this package does not load libsumo; `sumo_bridge.session` does. Everything it hands
out is plain data (numpy arrays, frozen dataclasses), so the planners in `aim/` and `dt/` can use
`sumo_bridge.geometry`, `sumo_bridge.routes` types and `sumo_bridge.scenarios` without a simulator.
"""
