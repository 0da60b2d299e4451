"""Settings for the long-running processes that step SUMO: the CLI's and every worker's."""
from __future__ import annotations

import collections
import gc
import multiprocessing
import signal
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, Protocol

from sumo_bridge.errors import SimulationError


BACKENDS = ("local", "ray")
"""Where worker processes run: this machine's process pool, or a Ray cluster (experiments/ray_pool.py)."""


class WorkerPool(Protocol):
    """What the suite uses of a pool of SUMO workers, local or Ray's."""

    workers: int

    def submit(self, fn: Callable, /, *args: Any) -> Future: ...

    def map(self, fn: Callable, *iterables: Iterable) -> Iterable: ...


class LocalPool(ProcessPoolExecutor):
    """`workers` processes on this machine, started fresh (a forked child would inherit the parent's
    libsumo)."""

    def __init__(self, workers: int) -> None:
        super().__init__(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                         initializer=_leave_interrupts_to_the_parent)
        self.workers = workers


@contextmanager
def process_pool(workers: int) -> Iterator[LocalPool]:
    """A `LocalPool`. Ctrl-C is the parent's alone: the workers ignore SIGINT, and when the parent is
    interrupted (or fails) it kills them at once instead of waiting for their queued work. What the
    parent writes from their results is written under a temporary name and renamed, so nothing
    half-made is left to pass for finished."""
    pool = LocalPool(workers)
    try:
        yield pool
    except BaseException:
        for process in list((pool._processes or {}).values()):  # the executor has no public kill
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def in_order(pool: WorkerPool, fn: Callable, calls: Iterable[tuple], ahead: int) -> Iterator[Any]:
    """`fn(*args)` for each args of `calls`, run in the pool, the results in order, with at most
    `ahead` calls submitted and not yet taken (so memory does not grow with the calls); what is still
    queued is cancelled if the caller stops early."""
    calls, queued = iter(calls), collections.deque()
    try:
        while True:
            while len(queued) < ahead and (args := next(calls, None)) is not None:
                queued.append(pool.submit(fn, *args))
            if not queued:
                return
            yield queued.popleft().result()
    except BrokenProcessPool as exc:
        raise worker_died(exc) from exc
    finally:
        for future in queued:
            future.cancel()


def worker_died(exc: BaseException) -> SimulationError:
    """The one-line error for a local worker process that died (killed, or SUMO crashed in it)."""
    return SimulationError(f"a SUMO worker process died ({exc}); rerun with --workers 1 to see why")


def _leave_interrupts_to_the_parent() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def settle_heap() -> None:
    """Move every object alive now (modules, nets, routes, coverage tables) out of the garbage
    collector's reach. Episodes allocate many small containers, and each full collection otherwise
    rescans these tens of thousands of long-lived objects (a fifth of a controlled step's time;
    docs/performance.md). Call after set-up; objects made later are collected as usual."""
    gc.collect()
    gc.freeze()
