"""Running the `intersect` command line as a user would: a fresh process each time."""
from __future__ import annotations

import subprocess
import sys


def intersect(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.cli", *args], capture_output=True, text=True,
                          timeout=600)


def intersect_in_background(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
