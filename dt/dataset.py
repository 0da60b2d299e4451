"""The offline dataset on disk: shards of flat arrays, an episode index, and a JSON manifest.

Layout of a dataset folder:

    manifest.json            resolved config, seed, counts, format version, shard list with checksums
    shard-aim-00000/         one shard: every array as a .npy file (memory-mapped on read)
        states.npy           (T, n, 6) float16   per step: the paper's state of every vehicle slot
        status.npy           (T, n)    int8      0 not yet entered, 1 driving, 2 left
        route_pos.npy        (T, n)    float16   front bumper's distance along its route [m]
        actions.npy          (T, n)    float16   commanded accelerations [m/s^2] (rollouts: the expert's)
        rewards.npy          (T,)      float32
        timesteps.npy        (T,)      int32     step index within the episode
        episodes.npy         (E,)      structured: offset, length, collision, source, seed, index, return
        final_states.npy     (E, n, 6) float16   per episode: the state after its last action
        final_status.npy     (E, n)    int8      and the status then (format 3 on)
        humans.npy           (E, n)    uint8     per episode: 1 where the slot's vehicle is human-driven (format 4 on)
        checksum             sha256 of the files above, in this order

T counts the steps of every episode of the shard end to end; episode e is rows
offset[e] .. offset[e] + length[e] - 1. An episode of source 'rollout' (DAgger, `experiments/dagger.py`)
was driven by a model: its actions are what the expert commanded in those states, and its `return` is
the return-to-go the model started from, so that its returns-to-go are the ones the model was given.
A shard is written under a temporary name and renamed, so a shard folder that exists is complete; its
checksum is checked again when the dataset is opened.

The arrays of `HALF_ARRAYS` are stored in float16 from format 5 (float32 before), which halves a
dataset. On the suite's networks that rounds a position by at most 6 cm and an acceleration by 0.0004
m/s^2, and a model trained on them has the float32 losses (docs/findings.md); an array that float16
would round by more than `HALF_TOLERANCE` is stored in float32. `Dataset.episode` and `windows`
return float32 whatever a shard stores, so every format reads the same way.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sumo_bridge.errors import SimulationError
from sumo_bridge.types import columns, stacked_states

FORMAT_VERSION = 5
READABLE_VERSIONS = (2, 3, 4, 5)
"""Format 2 lacks the final observations, 3 the human flags (read as none human), 2-4 store every float
array in float32; everything else reads them as before."""
ARRAYS = ("states", "status", "route_pos", "actions", "rewards", "timesteps", "episodes", "final_states", "final_status",
          "humans")
STEP_ARRAYS = ARRAYS[:6]
"""The arrays with one row per step (the others: one per episode)."""
HALF_ARRAYS = ("states", "route_pos", "actions", "final_states")
"""Stored in float16 (format 5 on), read as float32."""
HALF_TOLERANCE = 1 / 16
"""The largest rounding a float16 array may carry [m, m/s, rad, m/s^2]: a position within 256 m of the
junction, any speed, heading and acceleration of the suite's."""


def arrays_of(version: int) -> tuple[str, ...]:
    return ARRAYS if version >= 4 else ARRAYS[:9] if version == 3 else ARRAYS[:7]
EXPERT_SOURCE, COLLISION_SOURCE, ROLLOUT_SOURCE = "aim", "uncoordinated", "rollout"
"""The format's names of its episode sources: the expert's (collision-free) episodes, the collision
episodes, and DAgger's labelled rollouts, whatever controllers made them."""
SOURCES = {EXPERT_SOURCE: 0, COLLISION_SOURCE: 1, ROLLOUT_SOURCE: 2}
MAX_EPISODES = 10_000_000
"""Episodes a dataset may hold (the paper's is 614,400): more is refused before any is made."""
EPISODE_DTYPE = np.dtype([("offset", "<i8"), ("length", "<i4"), ("collision", "u1"), ("source", "u1"),
                          ("seed", "<i8"), ("index", "<i8"), ("return", "<f8")])


class DatasetError(SimulationError):
    """A dataset on disk is missing, truncated, corrupt or made from another config."""


@dataclass
class ShardData:
    """One shard in memory, ready to write."""

    states: np.ndarray
    status: np.ndarray
    route_pos: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    timesteps: np.ndarray
    episodes: np.ndarray
    final_states: np.ndarray
    final_status: np.ndarray
    humans: np.ndarray


def final_arrays(observations: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E, n, 6) states, (E, n) status and (E, n) human flags of each episode's last observation, for
    a shard."""
    return (stacked_states(observations).astype(np.float32),
            columns(observations, "status_codes", np.int8),
            np.array([o.human for o in observations], dtype=np.uint8))


def checksum_files(folder: Path, names: tuple[str, ...] = ARRAYS) -> str:
    digest = hashlib.sha256()
    for name in names:
        with open(folder / f"{name}.npy", "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def write_shard(data: ShardData, folder: Path) -> str:
    """Write a shard atomically (temporary folder, then rename); returns its checksum."""
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for name in ARRAYS:
        np.save(tmp / f"{name}.npy", _stored(name, getattr(data, name)), allow_pickle=False)
    digest = checksum_files(tmp)
    (tmp / "checksum").write_text(digest + "\n")
    os.replace(tmp, folder)
    return digest


def _stored(name: str, values: np.ndarray) -> np.ndarray:
    """The array as a shard stores it: `HALF_ARRAYS` in float16 where that rounds no value by more than
    `HALF_TOLERANCE` (so, positions within 256 m of the junction), else as they are."""
    if name not in HALF_ARRAYS:
        return values
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float16's range: inf, rounded too far
        half = values.astype(np.float16)
        rounded_too_far = np.abs(half.astype(np.float64) - values) > HALF_TOLERANCE
    return values if rounded_too_far.any() else half


def write_json_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def verify_shard(folder: Path, version: int = FORMAT_VERSION) -> str:
    """The shard's checksum, after checking that every file is there and matches it."""
    if not folder.is_dir():
        raise DatasetError(f"dataset shard missing: {folder}")
    try:
        expected = (folder / "checksum").read_text().strip()
        actual = checksum_files(folder, arrays_of(version))
    except OSError as exc:
        raise DatasetError(f"dataset shard {folder} is incomplete: {exc.strerror or exc}") from exc
    if actual != expected:
        raise DatasetError(f"dataset shard {folder} is corrupt: checksum mismatch")
    return actual


MANIFEST_KEYS = {"shards": list}
SHARD_KEYS = {"name": str, "checksum": str, "episodes": int}


def _check_manifest(manifest: object, path: Path) -> None:
    """The keys a reader relies on, each of its type: a damaged manifest is one line naming the key."""
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path} is damaged: not a mapping")
    for key, kind in MANIFEST_KEYS.items():
        if not isinstance(manifest.get(key), kind):
            raise DatasetError(f"{path} is damaged: '{key}' missing or not a {kind.__name__}")
    for k, entry in enumerate(manifest["shards"]):
        for key, kind in SHARD_KEYS.items():
            if not isinstance(entry, dict) or not isinstance(entry.get(key), kind):
                raise DatasetError(f"{path} is damaged: shard {k} has no '{key}' ({kind.__name__})")


def _read(name: str, stored: np.ndarray) -> np.ndarray:
    """A copy of stored rows, float32 for `HALF_ARRAYS` whatever the format stored."""
    return np.array(stored, dtype=np.float32) if name in HALF_ARRAYS else np.array(stored)


def share_of(path: Path | str, collision_share: float) -> tuple[int, int]:
    """The AIM episodes of the finished dataset at `path`, and the collision episodes a model trained with
    `collision_share` uses: that share of the AIM episodes, the first ones of the dataset."""
    n_aim = Dataset(path, verify=False).manifest["episodes"][EXPERT_SOURCE]
    return n_aim, int(round(collision_share * n_aim))


class Dataset:
    """Read-only view of a finished dataset; arrays are memory-mapped, nothing is loaded up front."""

    def __init__(self, path: Path | str, verify: bool = True, collision_episodes: int | None = None) -> None:
        """`collision_episodes`: use only the first this-many collision episodes (all when None), so
        one dataset serves trainings with several collision shares."""
        self.path = Path(path)
        manifest = self.path / "manifest.json"
        if not manifest.is_file():
            raise DatasetError(f"no finished dataset at {self.path} (manifest.json missing)")
        try:
            self.manifest = json.loads(manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{manifest} is not valid JSON: {exc}") from exc
        _check_manifest(self.manifest, manifest)
        self.version = self.manifest.get("format_version")
        if self.version not in READABLE_VERSIONS:
            raise DatasetError(f"{manifest}: format version {self.version}, this reader reads "
                               f"{', '.join(map(str, READABLE_VERSIONS))}")
        self.shards = [self._open_shard(entry, verify) for entry in self.manifest["shards"]]
        counts = [len(s["episodes"]) for s in self.shards]
        self._first = np.concatenate(([0], np.cumsum(counts)))
        self.n_episodes = int(self._first[-1])
        self._lengths = np.concatenate([np.asarray(s["episodes"]["length"]) for s in self.shards])
        collision = np.concatenate([np.asarray(s["episodes"]["source"]) == SOURCES[COLLISION_SOURCE]
                                    for s in self.shards])
        self.used = np.ones(self.n_episodes, dtype=bool)
        if collision_episodes is not None:
            if collision_episodes > collision.sum():
                raise DatasetError(f"{self.path} holds {int(collision.sum())} collision episodes, "
                                   f"{collision_episodes} were asked for")
            self.used[np.flatnonzero(collision)[collision_episodes:]] = False
        weights = np.where(self.used, self._lengths, 0)
        self._window_p = weights / weights.sum()

    def _open_shard(self, entry: dict, verify: bool) -> dict[str, np.ndarray]:
        folder = self.path / entry["name"]
        if verify and verify_shard(folder, self.version) != entry["checksum"]:
            raise DatasetError(f"dataset shard {folder} does not match the manifest's checksum")
        try:
            arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False)
                      for name in arrays_of(self.version)}
        except (OSError, ValueError) as exc:
            raise DatasetError(f"dataset shard {folder} cannot be read: {exc}") from exc
        if len(arrays["episodes"]) != entry["episodes"]:
            raise DatasetError(f"dataset shard {folder} holds {len(arrays['episodes'])} episodes, "
                               f"the manifest says {entry['episodes']}")
        return arrays

    def _locate(self, i: int) -> tuple[dict[str, np.ndarray], int]:
        """The shard that holds episode i, and its row there."""
        if not 0 <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range 0..{self.n_episodes - 1}")
        k = self._shard_of(i)
        return self.shards[k], i - int(self._first[k])

    def _shard_of(self, i: int) -> int:
        return int(np.searchsorted(self._first, i, side="right") - 1)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Arrays of episode i (copies), plus its index row under 'meta', its human flags (n,) under
        'humans' (none before format 4) and, from format 3, the state and status after its last action
        under 'final_state' and 'final_status'."""
        shard, row = self._locate(i)
        meta = shard["episodes"][row]
        lo, hi = int(meta["offset"]), int(meta["offset"]) + int(meta["length"])
        out = {name: _read(name, shard[name][lo:hi]) for name in STEP_ARRAYS}
        out["meta"] = meta
        out["humans"] = self._humans(shard, row)
        if "final_states" in shard:
            out["final_state"] = _read("final_states", shard["final_states"][row])
            out["final_status"] = np.array(shard["final_status"][row])
        return out

    @staticmethod
    def _humans(shard: dict[str, np.ndarray], row: int) -> np.ndarray:
        if "humans" in shard:
            return np.array(shard["humans"][row], dtype=np.uint8)
        return np.zeros(shard["states"].shape[1], dtype=np.uint8)

    def lengths(self) -> np.ndarray:
        """(n_episodes,) steps of every episode."""
        return self._lengths.copy()

    def windows(self, k: int, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`batch` random windows of `k` consecutive steps, episodes drawn in proportion to their length.

        A window that starts less than k steps from its episode's end is padded at the end; `mask` is 1 on
        real steps, `humans` 1 where a slot's vehicle is human-driven. Returns-to-go are computed within
        the episode: rtg[t] = sum of rewards from t on, or for a rollout the return it started from less
        the rewards before t (what the model was given).
        """
        eps = rng.choice(self.n_episodes, size=batch, p=self._window_p)
        n_slots, n_feat = self.shards[0]["states"].shape[1:]
        out = {"states": np.zeros((batch, k, n_slots, n_feat), np.float32),
               "status": np.zeros((batch, k, n_slots), np.int8),
               "route_pos": np.zeros((batch, k, n_slots), np.float32),
               "actions": np.zeros((batch, k, n_slots), np.float32),
               "rtg": np.zeros((batch, k), np.float32), "timesteps": np.zeros((batch, k), np.int32),
               "mask": np.zeros((batch, k), np.float32), "humans": np.zeros((batch, k, n_slots), np.uint8)}
        for b, i in enumerate(eps):
            shard, row = self._locate(int(i))
            meta = shard["episodes"][row]
            out["humans"][b] = self._humans(shard, row)
            length, offset = int(meta["length"]), int(meta["offset"])
            start = int(rng.integers(0, length))
            stop = min(start + k, length)
            rows = slice(offset + start, offset + stop)
            m = stop - start
            if meta["source"] == SOURCES[ROLLOUT_SOURCE]:
                rewards = np.asarray(shard["rewards"][offset:offset + stop], dtype=np.float64)
                out["rtg"][b, :m] = (float(meta["return"]) - np.concatenate(([0.0], np.cumsum(rewards[:-1]))))[start:]
            else:
                rewards = np.asarray(shard["rewards"][offset + start:offset + length], dtype=np.float64)
                out["rtg"][b, :m] = np.cumsum(rewards[::-1])[::-1][:m]
            for name in ("states", "status", "route_pos", "actions", "timesteps"):
                out[name][b, :m] = shard[name][rows]
            out["mask"][b, :m] = 1.0
        return out
