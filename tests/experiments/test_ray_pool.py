"""`--backend ray` on a local two-CPU Ray cluster: the same bytes as the local pool, a killed worker
survived, an address nothing answers at refused in one line."""
from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from experiments.config import load_experiment
from experiments.generate import generate
from experiments.simulate import SimulateJob, simulate, worker_pool
from sumo_bridge.env import EnvConfig
from sumo_bridge.netbuild import net_file
from tests.cli import intersect

pytestmark = [pytest.mark.sumo, pytest.mark.slow]
ray = pytest.importorskip("ray", reason="the ray extra is part of the test extra")

CONFIG = "dataset:\n  shard_episodes: 5\n  collision_share: 0.25\n  seed: 3\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster() -> dict[str, str]:
    """A Ray head on this machine with two CPUs, as `ray start --head` makes one, with token
    authentication (its token in the environment, not in the home folder); what a client sets to join."""
    ray_cli = str(Path(sys.executable).with_name("ray"))
    port = _free_port()
    joining = {"RAY_ADDRESS": f"127.0.0.1:{port}", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    env = {**os.environ, **joining}
    subprocess.run([ray_cli, "start", "--head", "--num-cpus", "2", "--port", str(port), "--include-dashboard",
                    "false", "--disable-usage-stats"], check=True, capture_output=True, timeout=180, env=env)
    yield joining
    subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120, env=env)


@pytest.fixture
def on_cluster(cluster, monkeypatch) -> None:
    """This process and the commands it starts join the cluster."""
    from ray._private.authentication_test_utils import reset_auth_token_state

    for name, value in cluster.items():
        monkeypatch.setenv(name, value)
    reset_auth_token_state()  # Ray read its authentication settings when it was imported


def files(folder: Path, pattern: str = "*") -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob(pattern)) if p.is_file()}


def test_generate_on_ray_writes_the_bytes_of_the_local_pool(tmp_path, on_cluster):
    config = tmp_path / "small.yaml"
    config.write_text(CONFIG)
    outs = {}
    for backend in ("local", "ray"):
        out = tmp_path / backend
        done = intersect("generate", "--config", str(config), "--episodes", "20", "--out", str(out),
                         "--backend", backend, "--no-progress")
        assert done.returncode == 0, done.stderr
        assert "16 aim + 4 collision episodes in 5 shards" in done.stdout
        outs[backend] = files(out)
    assert outs["ray"] == outs["local"]


def test_simulate_on_ray_writes_the_csvs_of_the_local_pool_and_ships_the_users_net(tmp_path, on_cluster):
    net = tmp_path / "mine.net.xml"  # a user's net: read by the workers from the copy sent with their tasks
    net.write_bytes(net_file("four_way").read_bytes() + f"<!-- {secrets.token_hex(8)} -->\n".encode())
    outs = {}
    for backend in ("local", "ray"):
        out = tmp_path / backend
        done = intersect("simulate", "--controller", "aim+filter", "--scenarios", "20", "--trajectories",
                         "--net-file", str(net), "--out", str(out), "--backend", backend, "--no-progress")
        assert done.returncode == 0, done.stderr
        outs[backend] = files(out, "*.csv")
    assert set(outs["ray"]) == {"episodes.csv", "trajectories.csv"}
    assert outs["ray"] == outs["local"]
    assert len(pd.read_csv(tmp_path / "ray" / "episodes.csv")) == 20
    copies = [p for p in (Path(tempfile.gettempdir()) / "intersect-ray").glob("*/mine.net.xml")]
    assert any(p.read_bytes() == net.read_bytes() for p in copies)


def test_actors_serve_calls_on_other_nets_and_controllers_as_the_local_pool_does(on_cluster):
    jobs = [SimulateJob(controller="aim", scenarios=6, seed=3),
            SimulateJob(controller="uncoordinated", scenarios=6, seed=3, env=EnvConfig(network="three_way")),
            SimulateJob(controller="sumo-priority", scenarios=6, seed=5)]
    local = [simulate(job, workers=2, progress=False)[0] for job in jobs]
    with worker_pool(None, "ray") as pool:
        assert pool.workers == 2
        pids = pool.worker_pids()
        remote = [simulate(job, progress=False, pool=pool)[0] for job in jobs]
        assert pool.worker_pids() == pids  # the same two actors served every call
    for a, b in zip(local, remote):
        pd.testing.assert_frame_equal(a, b)


def test_a_worker_killed_during_generation_is_survived_and_the_dataset_is_the_same(tmp_path, on_cluster):
    config = tmp_path / "small.yaml"
    config.write_text(CONFIG)
    cfg = load_experiment(config)
    generate(cfg, tmp_path / "whole", 120, workers=1, progress=False)
    cut = tmp_path / "cut"
    killed: dict = {}
    with worker_pool(None, "ray") as pool:
        pid = pool.worker_pids()[0]

        def kill_once_work_is_under_way() -> None:
            deadline = time.time() + 120
            while not list(cut.glob("shard-aim-*[0-9]")) and time.time() < deadline:
                time.sleep(0.01)
            killed["shards_written"] = len(list(cut.glob("shard-*[0-9]")))
            os.kill(pid, signal.SIGKILL)

        killer = threading.Thread(target=kill_once_work_is_under_way)
        killer.start()
        generate(cfg, cut, 120, progress=False, pool=pool)
        killer.join()
        assert pid not in pool.worker_pids()  # Ray restarted the actor
    assert killed["shards_written"] < 25 - 4  # of 25 shards: work was still queued when the kill came
    assert files(cut) == files(tmp_path / "whole")


def test_an_address_nothing_answers_at_is_one_line_and_no_hang(tmp_path):
    env = {**os.environ, "RAY_ADDRESS": f"127.0.0.1:{_free_port()}"}
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "experiments.cli", "simulate", "--controller", "aim",
                           "--scenarios", "2", "--out", str(tmp_path / "out"), "--backend", "ray", "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 2 and time.perf_counter() - start < 60
    assert done.stderr.count("\n") == 1 and "no Ray cluster answers at RAY_ADDRESS" in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()


def test_a_run_folder_ships_only_the_files_of_its_model(tmp_path):
    from experiments.ray_pool import _shipped_files

    for sub in ("checkpoint", "selected", "iterations/03"):
        (tmp_path / sub).mkdir(parents=True)
        (tmp_path / sub / "model.json").write_text(sub)
        (tmp_path / sub / "model.safetensors").write_bytes(b"w")
    assert _shipped_files(tmp_path) == [tmp_path / "selected" / "model.json", tmp_path / "selected" / "model.safetensors"]
    assert _shipped_files(tmp_path / "checkpoint") == [tmp_path / "checkpoint" / n for n in ("model.json", "model.safetensors")]


def test_without_ray_installed_the_backend_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    from tests.cli import intersect_here

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` then fails as where it is not installed
    done = intersect_here("simulate", "--controller", "aim", "--scenarios", "2", "--out", str(tmp_path / "out"),
                          "--backend", "ray", "--no-progress")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "--backend ray needs Ray: pip install" in done.stderr and not (tmp_path / "out").exists()
