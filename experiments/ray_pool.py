"""Ray as the worker pool (`--backend ray`): one actor per CPU, each owning one SUMO session.

`RayPool` offers what the suite uses of a `concurrent.futures` executor (`submit`, `map`), so every
command runs on it unchanged. The cluster is found as Ray finds it: `RAY_ADDRESS`, else a local instance
started here. Actors are kept for the pool's life, so their imports, SUMO session and controllers serve
task after task, as the local pool's processes do. A task runs one module-level function on plain
arguments and returns its result to the driver; no shared filesystem is assumed: the files a task reads
from the driver's disk (a trained model, a user's net) go with it (`SHIPPED_FIELDS`). An actor that dies
(its process killed, its node lost) is restarted by Ray and its unfinished tasks are run again; every
task is a pure function of its arguments, so the results do not change.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import socket
import sys
import tempfile
import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from sumo_bridge.errors import ConfigError, SimulationError

CONNECT_TIMEOUT_S = 5.0
"""How long the cluster's address may take to answer before the command gives up: Ray itself retries
an unreachable address for minutes."""
SHIPPED_FIELDS = ("model_path", "net_path")
"""Fields of a task's dataclass arguments that name a file or folder on the driver's disk. The driver
sends their content once per pool (Ray's object store); each worker keeps a copy under its temporary
folder, and the task reads that instead. A model path sends only its model folder's files
(`dt.config.model_folder`), not the run's other iterations."""
SHIPPED_PREFIX = "ray-shipped:"
ACTOR_RETRIES = 3
"""Times a task is handed to another actor when its actor is gone for good (Ray restarts it first)."""


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install -c constraints.txt -e '.[ray]'") from None
    return ray


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a cluster address 'host:port' or 'ray://host:port'; None for 'auto' and 'local'."""
    if address in ("auto", "local"):
        return None
    bare = address.split("://", 1)[-1]
    host, _, port = bare.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"RAY_ADDRESS '{address}' is not an address (expected host:port, ray://host:port or auto)")
    return host, int(port)


def check_reachable(address: str) -> None:
    """Refuse, in one line and within seconds, a cluster address that nothing answers at."""
    target = _host_port(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise SimulationError(f"no Ray cluster answers at RAY_ADDRESS={address} "
                              f"({exc.strerror or exc}); start one with 'ray start --head' or unset RAY_ADDRESS")


def connect() -> bool:
    """Join the cluster of `RAY_ADDRESS`, or start a local Ray instance when it is unset; returns whether
    this call started (and so must shut down) the connection."""
    ray = _ray()
    if ray.is_initialized():
        return False
    address = os.environ.get("RAY_ADDRESS") or None
    if address is not None:
        check_reachable(address)
    try:
        ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at RAY_ADDRESS={address}" if address else "a local Ray instance"
        raise SimulationError(f"cannot start or join {where}: {str(exc).splitlines()[0]}") from exc
    return True


class RayPool:
    """`workers` actors (default: one per CPU of the cluster), each running one task at a time."""

    def __init__(self, workers: int | None = None) -> None:
        ray = _ray()
        self._owns_connection = connect()
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            raise SimulationError("the Ray cluster has no CPUs to run SUMO workers on")
        if workers is not None and workers > cpus:
            print(f"intersect: warning: --workers {workers} is more than the Ray cluster's {cpus} CPUs; using "
                  f"{cpus}", file=sys.stderr)
        self.workers = min(workers or cpus, cpus)
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)(SumoWorker)
        self._actors = [actor.remote() for _ in range(self.workers)]
        self._idle = deque(self._actors)
        self._queue: deque[_Task] = deque()
        self._lock = threading.Lock()
        self._closed = False
        self._shipped: dict[tuple, tuple[str, Any]] = {}

    def submit(self, fn: Callable, *args: Any) -> Future:
        """Run `fn(*args)` on the first actor free; its result (or exception) comes back in the future."""
        args, files = self._portable(args)
        task = _Task(fn, args, files, Future())
        with self._lock:
            if self._closed:
                raise RuntimeError("the Ray pool is shut down")
            self._queue.append(task)
        self._dispatch()
        return task.future

    def map(self, fn: Callable, *iterables) -> list:
        futures = [self.submit(fn, *args) for args in zip(*iterables)]
        return [f.result() for f in futures]

    def worker_pids(self) -> list[int]:
        """The actors' process ids (a restarted actor has a new one)."""
        return _ray().get([a.pid.remote() for a in self._actors])

    def _dispatch(self) -> None:
        while True:
            with self._lock:
                if not self._idle or not self._queue:
                    return
                actor, task = self._idle.popleft(), self._queue.popleft()
            if not task.future.running() and not task.future.set_running_or_notify_cancel():  # cancelled
                with self._lock:
                    self._idle.appendleft(actor)
                continue
            done = actor.run.remote(task.fn, task.args, task.files).future()
            done.add_done_callback(lambda d, a=actor, t=task: self._finish(d, a, t))

    def _finish(self, done: Future, actor, task: _Task) -> None:
        """Called in Ray's thread when an actor's call ends: hand over its result, free the actor."""
        ray = _ray()
        exc = done.exception()
        with self._lock:
            self._idle.append(actor)
            retry = isinstance(exc, ray.exceptions.RayActorError) and task.tries < ACTOR_RETRIES and not self._closed
            if retry:  # the actor is gone for good: another one runs the task
                task.tries += 1
                self._queue.appendleft(task)
        if not retry and exc is not None:
            task.future.set_exception(_error(ray, exc))
        elif not retry:
            task.future.set_result(done.result())
        self._dispatch()

    def _portable(self, args: tuple) -> tuple[tuple, dict[str, Any]]:
        """The task's arguments with each shipped field's path replaced by a marker, and the markers'
        contents in the object store."""
        out, files = [], {}
        for arg in args:
            names = [n for n in SHIPPED_FIELDS if dataclasses.is_dataclass(arg) and getattr(arg, n, None) is not None]
            if names:
                arg = copy.copy(arg)  # not dataclasses.replace: the marker is no path to validate
                for name in names:
                    marker, ref = self._ship(getattr(arg, name))
                    object.__setattr__(arg, name, marker)
                    files[marker] = ref
            out.append(arg)
        return tuple(out), files

    def _ship(self, path: str) -> tuple[str, Any]:
        """The marker and object of `path`'s content, put in the object store once while it is unchanged."""
        paths = _shipped_files(Path(path))
        key = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in paths)
        if key not in self._shipped:
            content = {p.name: p.read_bytes() for p in paths}
            digest = hashlib.sha256(repr(sorted((k, hashlib.sha256(v).hexdigest()) for k, v in content.items()))
                                    .encode()).hexdigest()[:20]
            single = Path(path).name if Path(path).is_file() else None
            self._shipped[key] = (f"{SHIPPED_PREFIX}{digest}", _ray().put((content, single)))
        return self._shipped[key]

    def shutdown(self) -> None:
        """Cancel what is queued, end the actors, and leave a Ray instance this pool started."""
        ray = _ray()
        with self._lock:
            self._closed = True
            queued, self._queue = list(self._queue), deque()
        for task in queued:
            task.future.cancel()
        for a in self._actors:
            ray.kill(a, no_restart=True)
        if self._owns_connection:
            ray.shutdown()

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()


def _error(ray, exc: BaseException) -> BaseException:
    """What a task's future raises: the function's own exception, or one line for a failed worker."""
    if isinstance(exc, ray.exceptions.RayTaskError) and isinstance(exc.cause, BaseException):
        return exc.cause
    return SimulationError(f"a Ray worker failed: {str(exc).splitlines()[0]}")


@dataclass
class _Task:
    fn: Callable
    args: tuple
    files: dict[str, Any]
    future: Future
    tries: int = 0


def _shipped_files(path: Path) -> list[Path]:
    """The files a shipped path stands for: the file itself, or the files of its model folder."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ConfigError(f"not found: {path}")
    from dt.config import model_folder

    return [p for p in sorted(model_folder(path).iterdir()) if p.is_file()]


def _local_copy(marker: str, ref: Any) -> str:
    """This worker's copy of a shipped file or folder, written once (under a temporary name, then renamed)."""
    folder = Path(tempfile.gettempdir()) / "intersect-ray" / marker.removeprefix(SHIPPED_PREFIX)
    content, single = _ray().get(ref) if not folder.is_dir() else (None, None)
    if content is not None:
        tmp = folder.with_name(f"{folder.name}.{os.getpid()}.tmp")
        tmp.mkdir(parents=True, exist_ok=True)
        for name, data in content.items():
            (tmp / name).write_bytes(data)
        (tmp / ".single").write_text(single or "")
        try:
            os.replace(tmp, folder)
        except OSError:  # another worker of this node wrote it first
            for f in tmp.iterdir():
                f.unlink()
            tmp.rmdir()
    single = (folder / ".single").read_text()
    return str(folder / single) if single else str(folder)


class SumoWorker:
    """One Ray actor: a process of its own, so one SUMO session of its own, kept between tasks."""

    def run(self, fn: Callable, args: tuple, files: dict[str, Any]) -> Any:
        local = {marker: _local_copy(marker, ref) for marker, ref in files.items()}
        for arg in args:
            for name in SHIPPED_FIELDS:
                value = getattr(arg, name, None) if dataclasses.is_dataclass(arg) else None
                if isinstance(value, str) and value in local:
                    object.__setattr__(arg, name, local[value])
        return fn(*args)

    def pid(self) -> int:
        return os.getpid()
