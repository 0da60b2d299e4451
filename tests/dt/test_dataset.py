"""The dataset reader over a small generated dataset."""
from __future__ import annotations

import numpy as np
import pytest

from dt.dataset import Dataset, DatasetError
from experiments.config import load_experiment
from experiments.generate import generate

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    cfg_file = folder / "tiny.yaml"
    cfg_file.write_text("dataset:\n  shard_episodes: 6\n  collision_share: 0.25\n")
    out = folder / "data"
    generate(load_experiment(cfg_file), out, episodes=15, workers=1, progress=False)
    return out


def test_episodes_read_back_with_their_index(tiny):
    data = Dataset(tiny)
    assert data.n_episodes == 15
    sources = [int(data.episode(i)["meta"]["source"]) for i in range(15)]
    assert sources == [0] * 12 + [1] * 3  # 12 AIM, 3 collision episodes
    for i in range(15):
        ep = data.episode(i)
        t = len(ep["rewards"])
        assert ep["states"].shape == (t, 5, 6) and ep["actions"].shape == (t, 5) and ep["route_pos"].shape == (t, 5)
        driving = ep["status"] == 1
        assert np.all(np.diff(ep["route_pos"], axis=0)[driving[:-1] & driving[1:]] >= 0)
        assert np.array_equal(ep["timesteps"], np.arange(t))
        assert np.all(np.abs(ep["actions"]) <= 1.5 + 1e-6)
        assert bool(ep["meta"]["collision"]) == (i >= 12)
        assert ep["rewards"].sum() == pytest.approx(float(ep["meta"]["return"]), rel=1e-5)


def test_windows_carry_returns_to_go_and_a_mask(tiny):
    data = Dataset(tiny)
    w = data.windows(k=20, batch=64, rng=np.random.default_rng(0))
    assert w["states"].shape == (64, 20, 5, 6) and w["mask"].shape == (64, 20)
    real = w["mask"].astype(bool)
    assert np.all(real[:, 0])  # every window starts on a real step
    assert np.all(np.diff(w["mask"], axis=1) <= 0)  # padding only at the end
    # Return-to-go falls by the step's reward; at a window's last real step of an episode it equals the reward.
    ep = data.episode(0)
    rtg = np.cumsum(ep["rewards"][::-1].astype(np.float64))[::-1]
    assert rtg[0] == pytest.approx(ep["rewards"].sum(), rel=1e-6)
    assert np.all(w["rtg"][~real] == 0)


def test_a_corrupt_shard_is_named_on_load(tiny, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    target = copy / "shard-aim-00001" / "states.npy"
    raw = bytearray(target.read_bytes())
    raw[-1] ^= 0xFF
    target.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="shard-aim-00001.*corrupt"):
        Dataset(copy)
    target.write_bytes(bytes(raw[: len(raw) // 2]))  # truncated
    with pytest.raises(DatasetError, match="shard-aim-00001"):
        Dataset(copy)


def test_a_folder_without_manifest_is_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="manifest.json missing"):
        Dataset(tmp_path)


def test_one_dataset_serves_several_collision_shares(tiny):
    data = Dataset(tiny, collision_episodes=1)
    assert data.used.sum() == 13 and data.used[:13].all() and not data.used[13:].any()
    assert Dataset(tiny, collision_episodes=0).used.sum() == 12
    with pytest.raises(DatasetError, match="holds 3 collision episodes, 4 were asked for"):
        Dataset(tiny, collision_episodes=4)


def test_a_mixed_dataset_records_who_is_human_and_the_windows_carry_it(tmp_path):
    from sumo_bridge.scenarios import make_scenario

    cfg_file = tmp_path / "mixed.yaml"
    cfg_file.write_text("scenario:\n  human_share: 0.5\n  human_sigma: 0.5\ndataset:\n  shard_episodes: 4\n"
                        "  collision_share: 0.25\n")
    cfg = load_experiment(cfg_file)
    generate(cfg, tmp_path / "data", episodes=8, workers=1, progress=False)
    data = Dataset(tmp_path / "data")
    flags = [data.episode(i)["humans"] for i in range(data.n_episodes)]
    expert = [make_scenario(cfg.env.network, cfg.scenario, "train", cfg.dataset.seed, e, per_combination=True)
              for e in range(sum(data.episode(i)["meta"]["source"] == 0 for i in range(data.n_episodes)))]
    for f, scenario in zip(flags, expert):  # the scenario's own draw
        assert f.tolist() == [int(v.human) for v in scenario.vehicles]
    assert 0 < np.concatenate(flags).mean() < 1
    w = data.windows(k=10, batch=32, rng=np.random.default_rng(0))
    assert w["humans"].shape == (32, 10, 5) and set(np.unique(w["humans"])) == {0, 1}
    assert np.all(w["humans"] == w["humans"][:, :1])  # one mix per episode


def test_a_format_3_dataset_reads_with_nobody_human(tiny, tmp_path):
    import json
    import shutil

    from dt.dataset import arrays_of, checksum_files

    old = tmp_path / "old"
    shutil.copytree(tiny, old)
    manifest = json.loads((old / "manifest.json").read_text())
    for entry in manifest["shards"]:  # as format 3 wrote them: no human flags
        shard = old / entry["name"]
        (shard / "humans.npy").unlink()
        entry["checksum"] = checksum_files(shard, arrays_of(3))
        (shard / "checksum").write_text(entry["checksum"] + "\n")
    manifest["format_version"] = 3
    (old / "manifest.json").write_text(json.dumps(manifest))
    data = Dataset(old)
    assert data.episode(2)["humans"].tolist() == [0] * 5 and "final_state" in data.episode(2)
    assert not data.windows(k=5, batch=8, rng=np.random.default_rng(0))["humans"].any()


def _one_shard(folder, states: np.ndarray, route_pos: np.ndarray, actions: np.ndarray):
    """A dataset of one episode of len(states) steps, written by the suite's shard writer."""
    from dt.dataset import EPISODE_DTYPE, FORMAT_VERSION, SOURCES, ShardData, write_json_atomic, write_shard

    n = len(states)
    episodes = np.zeros(1, EPISODE_DTYPE)
    episodes[0] = (0, n, 0, SOURCES["aim"], 0, 0, float(n))
    shard = ShardData(states, np.ones((n, 5), np.int8), route_pos, actions, np.ones(n, np.float32),
                      np.arange(n, dtype=np.int32), episodes, states[-1:].copy(), np.full((1, 5), 2, np.int8),
                      np.zeros((1, 5), np.uint8))
    digest = write_shard(shard, folder / "s")
    write_json_atomic({"format_version": FORMAT_VERSION,
                       "shards": [{"name": "s", "source": "aim", "episodes": 1, "checksum": digest}]},
                      folder / "manifest.json")
    return Dataset(folder)


def test_states_route_positions_and_actions_are_stored_in_float16_and_read_as_float32(tmp_path):
    rng = np.random.default_rng(3)
    states = rng.uniform(-100, 100, (40, 5, 6)).astype(np.float32)
    route_pos = rng.uniform(0, 200, (40, 5)).astype(np.float32)
    actions = rng.uniform(-1.5, 1.5, (40, 5)).astype(np.float32)
    data = _one_shard(tmp_path, states, route_pos, actions)
    for name in ("states", "route_pos", "actions", "final_states"):
        assert np.load(tmp_path / "s" / f"{name}.npy").dtype == np.float16, name
    ep = data.episode(0)
    for name, original, bound in (("states", states, 1 / 32), ("route_pos", route_pos, 1 / 16),
                                  ("actions", actions, 1 / 2048)):
        assert ep[name].dtype == np.float32
        error = np.abs(ep[name] - original)
        assert error.max() <= bound and error.max() > 0, name  # rounded, within float16's step there
    assert ep["final_state"].dtype == np.float32 and np.abs(ep["final_state"] - states[-1]).max() <= 1 / 32
    w = data.windows(k=8, batch=4, rng=np.random.default_rng(0))
    assert all(w[name].dtype == np.float32 for name in ("states", "route_pos", "actions"))


def test_an_array_float16_would_round_too_far_is_stored_as_it_is(tmp_path):
    states = np.zeros((10, 5, 6), np.float32)
    states[:, :, 0] = 300.1  # beyond 256 m float16's step is 0.25 m
    data = _one_shard(tmp_path, states, np.full((10, 5), 1e5, np.float32), np.zeros((10, 5), np.float32))
    assert np.load(tmp_path / "s" / "states.npy").dtype == np.float32
    assert np.load(tmp_path / "s" / "route_pos.npy").dtype == np.float32  # beyond float16's range
    assert np.load(tmp_path / "s" / "actions.npy").dtype == np.float16
    ep = data.episode(0)
    assert np.array_equal(ep["states"], states) and np.all(ep["route_pos"] == 1e5)


def test_a_format_4_dataset_of_float32_arrays_reads_the_same(tiny, tmp_path):
    import json
    import shutil

    from dt.dataset import HALF_ARRAYS, checksum_files

    old = tmp_path / "old"
    shutil.copytree(tiny, old)
    manifest = json.loads((old / "manifest.json").read_text())
    for entry in manifest["shards"]:  # as format 4 wrote them: float32
        shard = old / entry["name"]
        for name in HALF_ARRAYS:
            np.save(shard / f"{name}.npy", np.load(shard / f"{name}.npy").astype(np.float32))
        entry["checksum"] = checksum_files(shard)
        (shard / "checksum").write_text(entry["checksum"] + "\n")
    manifest["format_version"] = 4
    (old / "manifest.json").write_text(json.dumps(manifest))
    new, four = Dataset(tiny), Dataset(old)
    for i in (0, 7, 14):
        a, b = new.episode(i), four.episode(i)
        for name in ("states", "route_pos", "actions", "final_state", "status", "rewards"):
            assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name
    rng = lambda: np.random.default_rng(5)
    wa, wb = new.windows(6, 16, rng()), four.windows(6, 16, rng())
    assert all(np.array_equal(wa[k], wb[k]) for k in wa)
