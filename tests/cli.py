"""Running the `intersect` command line as a user would: a fresh process each time."""
from __future__ import annotations

import io
import os
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path


def intersect(*args: str, cwd: Path | None = None, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    """`intersect ARGS` in a new process; `pythonpath` is put first on its Python path (a user's plug-ins)."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, "-m", "experiments.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd, env=env)


def console_script() -> str:
    """The installed `intersect` command of this environment."""
    return str(Path(sys.executable).with_name("intersect"))


def intersect_in_background(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def intersect_here(*args: str) -> subprocess.CompletedProcess:
    """`intersect ARGS` in this process: the same exit status and output as `intersect`, without a new
    interpreter and its imports (torch, matplotlib: several seconds) per call. For the errors that refuse
    a command, and for whole commands whose process does not matter to the test (not signals, not what a
    fresh process imports)."""
    from experiments import cli

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(list(args))
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
