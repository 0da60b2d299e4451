"""`intersect generate`: determinism, resuming, refusing a foreign config, config errors."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli import intersect, intersect_here, intersect_in_background

pytestmark = pytest.mark.sumo

CONFIG = "dataset:\n  shard_episodes: 5\n  collision_share: 0.25\n  seed: 3\n"



def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "small.yaml"
    path.write_text(CONFIG)
    return path


def test_same_config_gives_the_same_bytes_whatever_the_workers(tmp_path, config):
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        done = intersect("generate", "--config", str(config), "--episodes", "20", "--out", str(out),
                         "--workers", str(workers), "--no-progress")
        assert done.returncode == 0, done.stderr
        assert "16 aim + 4 collision episodes in 5 shards" in done.stdout
        outs.append(files(out))
    assert outs[0] == outs[1]


def test_an_interrupted_run_resumes_to_the_same_bytes(tmp_path, config):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert intersect("generate", "--config", str(config), "--episodes", "20", "--out", str(whole),
                     "--workers", "1", "--no-progress").returncode == 0
    proc = intersect_in_background("generate", "--config", str(config), "--episodes", "20", "--out", str(cut),
                                   "--workers", "1", "--no-progress")
    deadline = time.time() + 120
    while not (cut / "shard-aim-00000").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (cut / "manifest.json").exists()
    assert (cut / "shard-aim-00000").exists() and not (cut / "shard-uncoordinated-00000").exists()
    again = intersect("generate", "--config", str(config), "--episodes", "20", "--out", str(cut),
                      "--workers", "1", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert files(cut) == files(whole)


def _started(out: Path, proc: subprocess.Popen) -> None:
    """Wait until a background generate has made its first shard."""
    deadline = time.time() + 120
    while not list(out.glob("shard-*[0-9]")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None and list(out.glob("shard-*[0-9]")), "the background generate did not start"


def test_two_generates_into_one_folder_one_runs_the_other_refuses(tmp_path, config):
    alone, shared = tmp_path / "alone", tmp_path / "shared"
    assert intersect("generate", "--config", str(config), "--episodes", "100", "--out", str(alone),
                     "--workers", "1", "--no-progress").returncode == 0
    first = subprocess.Popen([sys.executable, "-m", "experiments.cli", "generate", "--config", str(config),
                              "--episodes", "100", "--out", str(shared), "--workers", "1", "--no-progress"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (shared / ".intersect.owner").exists() and first.poll() is None and time.time() < deadline:
        time.sleep(0.01)  # until the first holds the folder
    second = intersect_here("generate", "--config", str(config), "--episodes", "100", "--out", str(shared),
                            "--workers", "1", "--no-progress")  # in this process: refused at once
    assert second.returncode == 2 and second.stderr.count("\n") == 1, second.stderr
    assert f"{shared} is in use by intersect (pid {first.pid} on" in second.stderr
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert files(shared) == files(alone)


def test_ctrl_c_stops_generate_at_once_and_the_rerun_resumes_to_the_same_bytes(tmp_path, config):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    args = ["generate", "--config", str(config), "--episodes", "40", "--workers", "2", "--no-progress"]
    assert intersect(*args, "--out", str(whole)).returncode == 0
    # as from a terminal: SIGINT at its default even where the suite itself was started in the background
    # (a shell without job control starts background commands with SIGINT ignored, and children inherit it)
    proc = subprocess.Popen([sys.executable, "-m", "experiments.cli", *args, "--out", str(cut)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _started(cut, proc)
    start = time.perf_counter()
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    code = proc.wait(timeout=30)
    seconds, err = time.perf_counter() - start, proc.stderr.read()
    assert code == 130 and seconds < 2.0, (code, seconds, err)
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err, err
    assert not (cut / "manifest.json").exists()
    again = intersect(*args, "--out", str(cut))
    assert again.returncode == 0, again.stderr
    assert files(cut) == files(whole)


def test_a_dataset_whose_record_still_holds_selection_settings_is_accepted(tmp_path, config):
    out = tmp_path / "data"
    assert intersect("generate", "--config", str(config), "--episodes", "6", "--out", str(out),
                     "--no-progress").returncode == 0
    lock = out / "run.json"
    record = json.loads(lock.read_text())
    assert "selection" not in record["config"]  # how a model is chosen is not what a dataset is
    record["config"]["selection"] = {"scenarios": 0, "seed": 0}  # as datasets made before recorded it
    lock.write_text(json.dumps(record))
    done = intersect("generate", "--config", str(config), "--episodes", "6", "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr


def test_a_dataset_from_another_config_is_refused_and_left_alone(tmp_path, config):
    out = tmp_path / "data"
    assert intersect("generate", "--config", str(config), "--episodes", "6", "--out", str(out),
                     "--no-progress").returncode == 0
    before = files(out)
    other = tmp_path / "other.yaml"
    other.write_text(CONFIG.replace("seed: 3", "seed: 4"))
    done = intersect("generate", "--config", str(other), "--episodes", "6", "--out", str(out), "--no-progress")
    assert done.returncode == 2
    line = done.stderr.strip()
    assert "different config" in line and "\n" not in line and "config" in line
    assert files(out) == before


@pytest.mark.parametrize("text, message", [
    ("dataset:\n  shard_size: 5\n", "dataset.shard_size: unknown key"),
    ("dataset:\n  seed: three\n", "dataset.seed: expected int"),
    ("scenario:\n  n_vehicles: 20\n", "vehicles must be between 1 and 12"),
    ("env: [1, 2\n", "not valid YAML"),
    ("aim:\n  tile_m: -1\n", "aim.tile_m must be > 0"),
    ("dataset:\n  expert: dt\n", "dataset.expert: 'dt' is not a driving controller that needs no trained model"),
    ("dataset:\n  expert: telepathy\n", "unknown controller 'telepathy'"),
    ("backend: slurm\n", "backend: unknown backend 'slurm' (known: local, ray)"),
])
def test_bad_experiment_files_are_one_line_errors_and_write_nothing(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = tmp_path / "data"
    done = intersect_here("generate", "--config", str(path), "--out", str(out), "--no-progress")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and str(path) in lines[0], done.stderr
    assert not out.exists()


def test_a_missing_experiment_file_is_named(tmp_path):
    done = intersect_here("generate", "--config", str(tmp_path / "nope.yaml"), "--no-progress")
    assert done.returncode == 2 and "experiment file not found" in done.stderr


def test_every_experiment_file_in_the_repo_validates():
    from experiments.config import load_experiment

    for path in sorted(Path("experiments").glob("*.yaml")):
        load_experiment(path)


@pytest.mark.slow
def test_the_replanning_expert_makes_its_own_data(tmp_path):
    # Same scenarios, another expert: the AIM episodes differ; aim-replan's crossings are quicker than
    # the paper-style manager's, and those of the default AIM (offers) quicker still.
    import numpy as np

    from dt.dataset import Dataset

    lengths = {}
    for expert in ("aim-fcfs", "aim-replan", "aim"):
        path = tmp_path / f"{expert}.yaml"
        path.write_text(CONFIG.replace("collision_share: 0.25", "collision_share: 0.0") + f"  expert: {expert}\n")
        done = intersect("generate", "--config", str(path), "--episodes", "10", "--out", str(tmp_path / expert),
                         "--no-progress")
        assert done.returncode == 0, done.stderr
        lengths[expert] = Dataset(tmp_path / expert).lengths()
    assert len(lengths["aim-fcfs"]) == len(lengths["aim-replan"]) == len(lengths["aim"]) == 10
    assert not np.array_equal(lengths["aim-fcfs"], lengths["aim-replan"])
    assert lengths["aim"].sum() < lengths["aim-replan"].sum() < lengths["aim-fcfs"].sum()


@pytest.mark.sumo
def test_a_cached_environment_is_made_again_once_another_net_is_loaded():
    # libsumo runs one simulation per process: after something else loads another net (a tiled one
    # here), generate's cached environment would add vehicles to routes that no longer exist.
    from experiments.config import ExperimentConfig
    from experiments.generate import _env
    from experiments.registry import make_controller
    from sumo_bridge.batch import TiledEnvs
    from sumo_bridge.env import EnvConfig
    from sumo_bridge.episode import run_episode
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario

    cfg = ExperimentConfig()
    first = _env(cfg)
    assert first.session.is_current and _env(cfg) is first
    TiledEnvs(EnvConfig(), 2)
    assert not first.session.is_current
    again = _env(cfg)
    assert again is not first and again.session.is_current
    record = run_episode(again, make_controller("aim"), make_scenario("four_way", ScenarioConfig(), "test", 0, 0))
    assert record.metrics["vehicles_left"] == 5
