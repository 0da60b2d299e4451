"""Settings for the long-running processes that step SUMO: the CLI's and every worker's."""
from __future__ import annotations

import gc
import multiprocessing
import signal
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager


@contextmanager
def process_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """Worker processes, started fresh (a forked child would inherit the parent's libsumo). Ctrl-C is
    the parent's alone: the workers ignore SIGINT, and when the parent is interrupted (or fails) it
    kills them at once instead of waiting for their queued work. What they were writing is written
    under a temporary name and renamed, so nothing half-made is left to pass for finished."""
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_leave_interrupts_to_the_parent)
    try:
        yield pool
    except BaseException:
        for process in list((pool._processes or {}).values()):  # the executor has no public kill
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _leave_interrupts_to_the_parent() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def settle_heap() -> None:
    """Move every object alive now (modules, nets, routes, coverage tables) out of the garbage
    collector's reach. Episodes allocate many small containers, and each full collection otherwise
    rescans these tens of thousands of long-lived objects (a fifth of a controlled step's time;
    docs/performance.md). Call after set-up; objects made later are collected as usual."""
    gc.collect()
    gc.freeze()
