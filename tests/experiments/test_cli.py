"""The `intersect` command line: whole runs as a user would start them, in fresh processes; the user
errors in this process (`cli.main`), since each is refused before any work starts."""
from __future__ import annotations

import pandas as pd
import pytest

from experiments import cli
from experiments.simulate import EPISODE_COLUMNS, TRAJECTORY_COLUMNS
from sumo_bridge.netbuild import net_file
from tests.cli import intersect

pytestmark = pytest.mark.sumo



@pytest.mark.parametrize("controller", ["uncoordinated", "sumo-right-before-left"])
def test_same_seed_gives_identical_csvs_whatever_the_workers(tmp_path, controller):
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        done = intersect("simulate", "--controller", controller, "--scenarios", "12", "--seed", "4",
                         "--trajectories", "--workers", str(workers), "--out", str(out), "--no-progress")
        assert done.returncode == 0, done.stderr
        outs.append(out)
    for name in ("episodes.csv", "trajectories.csv"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()
    episodes = pd.read_csv(outs[0] / "episodes.csv")
    assert list(episodes.columns) == list(EPISODE_COLUMNS) and len(episodes) == 12
    assert list(episodes["scenario"]) == list(range(12))
    traj = pd.read_csv(outs[0] / "trajectories.csv")
    assert list(traj.columns) == list(TRAJECTORY_COLUMNS)
    assert set(traj["scenario"]) == set(range(12)) and traj["speed_mps"].between(0, 13.89).all()


def test_scenario_i_is_the_same_for_every_controller(tmp_path):
    lengths = {}
    for controller in ("uncoordinated", "sumo-priority"):
        out = tmp_path / controller
        done = intersect("simulate", "--controller", controller, "--scenarios", "3", "--workers", "1",
                         "--trajectories", "--out", str(out), "--no-progress")
        assert done.returncode == 0, done.stderr
        traj = pd.read_csv(out / "trajectories.csv")
        first = traj.sort_values("time_s").groupby(["scenario", "vehicle"]).first()
        lengths[controller] = first[["route", "time_s"]]
    pd.testing.assert_frame_equal(lengths["uncoordinated"], lengths["sumo-priority"])


def _bad_net(tmp_path):
    path = tmp_path / "broken.net.xml"
    path.write_text("<net><edge id='x'")
    return str(path)


def _file_in_the_way(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    return str(blocker / "out")


ERROR_CASES = {
    "unknown network": (["--network", "five_way"], "unknown network 'five_way'"),
    "unknown controller": (["--controller", "telepathy"], "unknown controller 'telepathy'"),
    "too few vehicles": (["--vehicles", "0"], "vehicles must be between 1 and 12"),
    "too many vehicles": (["--vehicles", "13"], "vehicles must be between 1 and 12"),
    "missing net file": (["--net-file", "/nonexistent/four_way.net.xml"], "net file not found"),
    "sumo cannot start": (["--net-file", _bad_net], "SUMO could not start"),
    "a net of another network": (["--net-file", lambda tmp: str(net_file("four_way")), "--network", "three_way"],
                                 "has arms E, N, S, W; network three_way has E, S, W"),
    "unwritable out dir": (["--out", _file_in_the_way], "cannot create output folder"),
    "bad option value": (["--scenarios", "many"], "invalid int value"),
    "internal stream": (["--stream", "rollout"], "unknown scenario stream 'rollout' (known: test, train, validation)"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_user_errors_are_one_line_and_leave_no_output(tmp_path, capsys, case):
    extra, message = ERROR_CASES[case]
    extra = [e(tmp_path) if callable(e) else e for e in extra]
    args = {"--controller": "uncoordinated", "--scenarios": "3", "--out": str(tmp_path / "out")}
    for key, value in zip(extra[::2], extra[1::2]):
        args[key] = value
    code = cli.main(["simulate", "--no-progress", *[x for kv in args.items() for x in kv]])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("intersect: error:") and message in lines[0], err
    assert not list(tmp_path.rglob("episodes.csv")) and not list(tmp_path.rglob("*.tmp"))


def test_more_workers_than_cores_is_said_in_one_warning_and_the_run_goes_on(tmp_path):
    import os

    cores = len(os.sched_getaffinity(0))
    done = intersect("simulate", "--controller", "uncoordinated", "--scenarios", "3", "--workers", str(cores + 50),
                     "--out", str(tmp_path / "out"), "--no-progress")
    assert done.returncode == 0, done.stderr
    warning, = done.stderr.strip().splitlines()
    assert warning == (f"intersect: warning: --workers {cores + 50} is more than the {cores} cores here; the extra "
                       f"SUMO processes only compete for them")
    assert len(pd.read_csv(tmp_path / "out" / "episodes.csv")) == 3


def test_the_command_line_and_its_workers_start_without_torch():
    """A run that drives no model loads no torch, in the parent or in a spawned worker (which imports
    the parent's main module): torch is a few seconds of start-up per process."""
    import subprocess
    import sys

    code = ("import sys, experiments.cli, experiments.simulate, experiments.generate, experiments.run; "
            "print(sorted(m for m in ('torch', 'dt.model', 'dt.train', 'dt.policy') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("controller, noise, warned", [("random+filter", "0.05", True),
                                                      ("random+filter", "0.03", False), ("random", "0.05", False)])
def test_a_filtered_controller_beyond_the_validated_noise_is_warned_of_and_runs(tmp_path, capsys, controller, noise,
                                                                               warned):
    code = cli.main(["simulate", "--controller", controller, "--speed-noise", noise, "--scenarios", "2",
                     "--workers", "1", "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 0 and len(pd.read_csv(tmp_path / "out" / "episodes.csv")) == 2
    if warned:
        assert err == [f"intersect: warning: the safety filter was validated up to speed noise 0.03; at {noise} its "
                       f"guarantee no longer holds and filtered controllers may collide (docs/design.md)"]
    else:
        assert err == []
