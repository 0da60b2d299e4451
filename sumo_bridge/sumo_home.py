"""Where SUMO lives: the one place in the suite that resolves it.

SUMO comes from PyPI (`eclipse-sumo`); its `sumo` package folder is SUMO_HOME.
"""
from __future__ import annotations

import os
from functools import cache
from pathlib import Path

from sumo_bridge.errors import SumoStartError


@cache
def sumo_home() -> Path:
    """The SUMO installation folder (the `sumo` package from eclipse-sumo)."""
    try:
        import sumo
    except ImportError as exc:
        raise SumoStartError("SUMO is not installed: the Python package 'eclipse-sumo' is missing") from exc
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> Path:
    """Path of a SUMO executable such as 'netconvert' or 'sumo'."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoStartError(f"SUMO executable not found: {path}")
    return path


def export_sumo_home() -> None:
    """Set SUMO_HOME for libsumo, which reads it for its data files; called once before it loads."""
    os.environ.setdefault("SUMO_HOME", str(sumo_home()))
