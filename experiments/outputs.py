"""The folder a command writes into: checked before the work starts, held by one command at a time,
and not left behind empty when the command fails.

A command holds its folder through an OS lock on `LOCK_NAME` inside it (released by the OS when the
process dies, so a lock left by a killed run is simply taken over) and names itself in `OWNER_NAME`,
so that a second command into the same folder is refused in one line that says who holds it.
"""
from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

from sumo_bridge.errors import ConfigError

LOCK_NAME = ".intersect.lock"
OWNER_NAME = ".intersect.owner"


def _owner(folder: Path) -> str:
    try:
        return (folder / OWNER_NAME).read_text().strip() or "another intersect command"
    except OSError:
        return "another intersect command"


def _create(folder: Path) -> bool:
    """Make the folder if needed; True if this call made it."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"cannot use {folder} as the output folder: it is a file")
    existed = folder.is_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output folder {folder}: {exc.strerror or exc}") from exc
    if not os.access(folder, os.W_OK | os.X_OK):
        if not existed:
            folder.rmdir()
        raise ConfigError(f"output folder {folder} is not writable")
    return not existed


def _remove_if_empty(folder: Path) -> None:
    """Remove a folder this command made, if nothing but its own lock files is in it."""
    try:
        if not any(p.name not in (LOCK_NAME, OWNER_NAME) for p in folder.iterdir()):
            for name in (LOCK_NAME, OWNER_NAME):
                (folder / name).unlink(missing_ok=True)
            folder.rmdir()
    except OSError:
        pass


@contextmanager
def output_folder(folder: Path) -> Iterator[Path]:
    """Hold `folder` for this command: made if missing (and checked writable), locked against a second
    command, and removed again if the command fails before writing anything into it."""
    folder = Path(folder)
    made = _create(folder)
    had_lock_file = (folder / LOCK_NAME).exists()
    try:
        with open(folder / LOCK_NAME, "a"):  # can a file be made here at all (a folder like /proc says yes)
            pass
    except OSError as exc:
        if made:
            _remove_if_empty(folder)
        raise ConfigError(f"output folder {folder} is not writable: {exc.strerror or exc}") from exc
    lock = FileLock(str(folder / LOCK_NAME))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        if not had_lock_file:
            (folder / LOCK_NAME).unlink(missing_ok=True)
        raise ConfigError(f"{folder} is in use by {_owner(folder)}; wait for it to finish or choose another "
                          f"output folder") from None
    try:
        (folder / OWNER_NAME).write_text(f"intersect (pid {os.getpid()} on {socket.gethostname()}, "
                                         f"since {time.strftime('%Y-%m-%d %H:%M:%S')})\n")
        yield folder
    except BaseException:
        (folder / OWNER_NAME).unlink(missing_ok=True)
        lock.release()
        if made:
            _remove_if_empty(folder)
        elif not had_lock_file:  # a refused command leaves the folder as it found it
            (folder / LOCK_NAME).unlink(missing_ok=True)
        raise
    else:  # the lock file stays: removing it would let two commands lock two files of one name
        (folder / OWNER_NAME).unlink(missing_ok=True)
        lock.release()
