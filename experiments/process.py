"""Settings for the long-running processes that step SUMO: the CLI's and every worker's."""
from __future__ import annotations

import gc


def settle_heap() -> None:
    """Move every object alive now (modules, nets, routes, coverage tables) out of the garbage
    collector's reach. Episodes allocate many small containers, and each full collection otherwise
    rescans these tens of thousands of long-lived objects (a fifth of a controlled step's time;
    docs/performance.md). Call after set-up; objects made later are collected as usual."""
    gc.collect()
    gc.freeze()
