from __future__ import annotations

import pytest

from sumo_bridge.env import EnvConfig, IntersectionEnv

_CACHE: dict[tuple, IntersectionEnv] = {}


@pytest.fixture
def make_env():
    """An IntersectionEnv on this process's SUMO; libsumo holds one simulation, so only the latest is live
    (a test that ran `run_chunk` in this process may have loaded another net since: `is_current`)."""

    def make(network: str = "four_way", junction_type: str = "priority", **cfg) -> IntersectionEnv:
        key = (network, junction_type, tuple(sorted(cfg.items())))
        if key not in _CACHE or not _CACHE[key].session.is_current:
            _CACHE.clear()
            _CACHE[key] = IntersectionEnv(EnvConfig(network=network, **cfg), junction_type)
        return _CACHE[key]

    return make


@pytest.fixture(scope="session")
def sumo_pool():
    """Two SUMO worker processes for the session (per test process): the tests that simulate many
    scenarios share them, as `intersect run` shares its pool across evaluations, instead of starting
    two processes, their imports and SUMO sessions per call."""
    from experiments.simulate import worker_pool

    with worker_pool(2) as pool:
        yield pool
