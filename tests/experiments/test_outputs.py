"""One command per output folder: a second is refused naming the first; a killed one's lock is taken over."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from experiments.outputs import LOCK_NAME, OWNER_NAME, output_folder
from sumo_bridge.errors import ConfigError
from tests.cli import intersect


def test_a_second_command_into_a_held_folder_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "out"
    with output_folder(out):
        done = intersect("simulate", "--controller", "uncoordinated", "--scenarios", "2", "--workers", "1",
                         "--out", str(out), "--no-progress")
        assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
        assert f"{out} is in use by intersect (pid {os.getpid()} on" in done.stderr
        with pytest.raises(ConfigError, match="is in use by"):
            with output_folder(out):
                pass
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # held no more, nothing else written


def test_a_lock_left_by_a_killed_command_is_taken_over(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom pathlib import Path\n"
                               "from experiments.outputs import output_folder\n"
                               "with output_folder(Path(sys.argv[1])):\n    print('held', flush=True)\n"
                               "    time.sleep(600)\n", str(out)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(ConfigError, match=f"pid {holder.pid} on"):
        with output_folder(out):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    start = time.perf_counter()
    with output_folder(out):
        assert f"pid {os.getpid()} on" in (out / OWNER_NAME).read_text()
    assert time.perf_counter() - start < 1.0


def test_a_failed_command_removes_the_folder_it_made_and_only_that(tmp_path):
    with pytest.raises(RuntimeError):
        with output_folder(tmp_path / "new"):
            raise RuntimeError("the work failed")
    assert not (tmp_path / "new").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "kept.csv").write_text("x\n")
    with pytest.raises(RuntimeError):
        with output_folder(tmp_path / "old"):
            raise RuntimeError("the work failed")
    assert sorted(p.name for p in (tmp_path / "old").iterdir()) == ["kept.csv"]
