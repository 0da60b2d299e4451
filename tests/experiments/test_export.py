"""`intersect export`: a dataset out as Minari, read back by Minari exactly as the suite reads it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dt.dataset import Dataset
from tests.cli import intersect, intersect_here

pytestmark = pytest.mark.sumo
minari = pytest.importorskip("minari")  # the test extra installs it: this only guards a bare checkout

CONFIG = "dataset:\n  shard_episodes: 4\n  collision_share: 0.5\n  seed: 2\n"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("export")
    (folder / "small.yaml").write_text(CONFIG)
    out = folder / "data"
    done = intersect("generate", "--config", str(folder / "small.yaml"), "--episodes", "9", "--out", str(out),
                     "--no-progress", "--workers", "1")
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture
def minari_root(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_minari_reads_back_every_episode_bit_for_bit(dataset, minari_root):
    done = intersect_here("export", "--dataset", str(dataset), "--minari", "intersect/tiny-v0")
    assert done.returncode == 0, done.stderr
    ours = Dataset(dataset)
    theirs = minari.load_dataset("intersect/tiny-v0")
    assert theirs.total_episodes == ours.n_episodes == 9 and f"{ours.n_episodes} episodes" in done.stdout
    sources = set()
    for i, episode in enumerate(theirs.iterate_episodes()):
        mine = ours.episode(i)
        steps = len(mine["rewards"])
        assert np.asarray(episode.actions).tobytes() == mine["actions"].tobytes()
        assert np.asarray(episode.rewards).tobytes() == mine["rewards"].tobytes()
        obs = np.asarray(episode.observations)
        assert obs.shape == (steps + 1, 5, 7)
        assert np.array_equal(obs[:-1, :, 6], mine["status"]) and np.array_equal(obs[-1, :, 6], mine["final_status"])
        assert np.allclose(obs[:-1, :, :2], mine["states"][..., :2])  # positions are inside the arena
        ended = np.asarray(episode.terminations) | np.asarray(episode.truncations)
        assert ended.tolist() == [False] * (steps - 1) + [True]
        assert bool(episode.terminations[-1]) == (bool(mine["meta"]["collision"]) or (mine["final_status"] == 2).all())
        sources.add(int(episode.infos["source"][0]))
    assert sources == {0, 1}  # the expert's and the collision episodes
    spec = theirs.spec.env_spec
    assert spec.id == "intersect/Intersection-v0"
    made_with = json.loads((dataset / "manifest.json").read_text())["config"]
    assert spec.kwargs["scenario_cfg"] == made_with["scenario"] and spec.kwargs["env_cfg"] == made_with["env"]


def test_the_recorded_spec_makes_the_environment(dataset, minari_root):
    assert intersect_here("export", "--dataset", str(dataset), "--minari", "intersect/spec-v0").returncode == 0
    env = minari.load_dataset("intersect/spec-v0").recover_environment()
    try:
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.shape == (5, 7) and np.isfinite(reward)
    finally:
        env.close()


def test_an_existing_id_is_refused_and_left_alone(dataset, minari_root):
    assert intersect_here("export", "--dataset", str(dataset), "--minari", "intersect/twice-v0").returncode == 0
    before = sorted(p.stat().st_mtime_ns for p in minari_root.rglob("*") if p.is_file())
    again = intersect_here("export", "--dataset", str(dataset), "--minari", "intersect/twice-v0")
    assert again.returncode == 2 and "exists already" in again.stderr and again.stderr.count("\n") == 1
    assert sorted(p.stat().st_mtime_ns for p in minari_root.rglob("*") if p.is_file()) == before


def test_a_corrupt_shard_is_named_and_nothing_is_exported(dataset, minari_root, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    shard = sorted(broken.glob("shard-*"))[1]
    actions = shard / "actions.npy"
    actions.write_bytes(actions.read_bytes()[:-8] + b"\xff" * 8)  # last value NaN: the checksum must catch it
    done = intersect_here("export", "--dataset", str(broken), "--minari", "intersect/broken-v0")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert str(shard) in done.stderr and "corrupt" in done.stderr
    assert not (minari_root / "intersect" / "broken-v0").exists()


def test_a_format_2_dataset_still_reads_but_is_not_exported(dataset, minari_root, tmp_path):
    import shutil

    from dt.dataset import arrays_of, checksum_files

    old = tmp_path / "old"
    shutil.copytree(dataset, old)
    manifest = json.loads((old / "manifest.json").read_text())
    for entry in manifest["shards"]:  # as format 2 wrote them: no final observations
        shard = old / entry["name"]
        for name in ("final_states", "final_status"):
            (shard / f"{name}.npy").unlink()
        entry["checksum"] = checksum_files(shard, arrays_of(2))
        (shard / "checksum").write_text(entry["checksum"] + "\n")
    manifest["format_version"] = 2
    (old / "manifest.json").write_text(json.dumps(manifest))
    data, new = Dataset(old), Dataset(dataset)
    assert data.n_episodes == new.n_episodes and "final_state" not in data.episode(0)
    assert np.array_equal(data.episode(3)["actions"], new.episode(3)["actions"])
    done = intersect_here("export", "--dataset", str(old), "--minari", "intersect/old-v0")
    assert done.returncode == 2 and "format 2 keeps no final observations" in done.stderr
    assert not (minari_root / "intersect" / "old-v0").exists()
