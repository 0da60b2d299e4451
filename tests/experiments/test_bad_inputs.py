"""Every subcommand on a table of bad inputs: exit 2, one line on stderr naming the problem, no
traceback, and nothing new or changed on disk. The cases run in this process (`cli.main`): they are
refused before any work starts."""
from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.cli import intersect, intersect_here

pytestmark = pytest.mark.sumo

TINY = ("dataset:\n  shard_episodes: 4\n  collision_share: 0.5\n"
        "train:\n  iterations: 1\n  steps_per_iteration: 2\n  batch_size: 2\n  warmup_steps: 1\n"
        "model:\n  context_k: 4\n  n_layer: 1\n  n_head: 1\n  n_embd: 8\n")


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    """A small dataset and a trained model, for the cases that damage copies of them."""
    folder = tmp_path_factory.mktemp("made")
    (folder / "tiny.yaml").write_text(TINY)
    done = intersect("generate", "--config", str(folder / "tiny.yaml"), "--episodes", "6", "--out",
                     str(folder / "data"), "--workers", "1", "--no-progress")
    assert done.returncode == 0, done.stderr
    done = intersect("train", "--config", str(folder / "tiny.yaml"), "--dataset", str(folder / "data"), "--out",
                     str(folder / "run"), "--no-progress")
    assert done.returncode == 0, done.stderr
    return folder


def _yaml(text: str) -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, made: Path) -> list[str]:
        (tmp / "bad.yaml").write_bytes(text.encode() if isinstance(text, str) else text)
        return ["generate", "--config", str(tmp / "bad.yaml"), "--out", str(tmp / "out"), "--no-progress"]
    return setup


def _binary_yaml(tmp: Path, made: Path) -> list[str]:
    (tmp / "bad.yaml").write_bytes(b"\xff\xfe\x00\x81binary")
    return ["run", str(tmp / "bad.yaml"), "--out", str(tmp / "out")]


def _simulate(*extra: str) -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, made: Path) -> list[str]:
        args = [a.replace("{run}", str(tmp / "run")) for a in extra]
        return ["simulate", "--scenarios", "2", "--workers", "1", "--out", str(tmp / "out"), "--no-progress", *args]
    return setup


def _damaged_model(damage: Callable[[Path], None], *extra: str) -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, made: Path) -> list[str]:
        shutil.copytree(made / "run", tmp / "run")
        damage(tmp / "run" / "checkpoint")
        return _simulate("--controller", "dt", "--model", "{run}", *extra)(tmp, made)
    return setup


def _edit_json(name: str, edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def damage(folder: Path) -> None:
        data = json.loads((folder / name).read_text())
        edit(data)
        (folder / name).write_text(json.dumps(data))
    return damage


def _damaged_dataset(damage: Callable[[Path], None], command: str = "train") -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, made: Path) -> list[str]:
        shutil.copytree(made / "data", tmp / "data")
        damage(tmp / "data")
        if command == "generate":
            return ["generate", "--config", str(made / "tiny.yaml"), "--episodes", "6", "--out", str(tmp / "data"),
                    "--no-progress"]
        return ["train", "--config", str(made / "tiny.yaml"), "--dataset", str(tmp / "data"), "--out",
                str(tmp / "out"), "--no-progress"]
    return setup


def _damaged_run(damage: Callable[[Path], None]) -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, made: Path) -> list[str]:
        shutil.copytree(made / "run", tmp / "run")
        damage(tmp / "run" / "checkpoint")
        longer = tmp / "longer.yaml"
        longer.write_text(TINY.replace("iterations: 1", "iterations: 2"))
        return ["train", "--config", str(longer), "--dataset", str(made / "data"), "--out", str(tmp / "run"),
                "--no-progress"]
    return setup


def _cache_is_a_file(tmp: Path, made: Path) -> list[str]:
    (tmp / "cache").write_text("not a folder")
    return ["simulate", "--controller", "aim", "--scenarios", "2", "--workers", "1", "--out", str(tmp / "out"),
            "--no-progress"]


def _garbage(name: str) -> Callable[[Path], None]:
    return lambda folder: (folder / name).write_bytes(b"\x00garbage, not a tensor file")


def _truncate(name: str) -> Callable[[Path], None]:
    return lambda folder: (folder / name).write_bytes((folder / name).read_bytes()[:100])


CASES: dict[str, tuple[Callable[[Path, Path], list[str]], str]] = {
    # non-finite and out-of-range numbers, from the command line and from YAML alike
    "target return nan": (_simulate("--controller", "aim", "--target-return", "nan"),
                          "--target-return: must be a finite number >= 0, got 'nan'"),
    "target return inf": (_simulate("--controller", "aim", "--target-return", "inf"), "--target-return: must be"),
    "target return -inf": (_simulate("--controller", "aim", "--target-return=-inf"), "--target-return: must be"),
    "target return negative": (_simulate("--controller", "aim", "--target-return", "-1"), "--target-return: must be"),
    "speed noise nan": (_simulate("--controller", "aim", "--speed-noise", "nan"), "--speed-noise: must be a finite"),
    "speed noise too large": (_simulate("--controller", "aim", "--speed-noise", "1.5"), "speed_noise must be in [0, 1)"),
    "human share too large": (_simulate("--controller", "aim", "--human-share", "1.2"), "human_share must be in [0, 1]"),
    "human sigma nan": (_simulate("--controller", "aim", "--human-sigma", "nan"), "--human-sigma: must be a finite"),
    "baselines human share negative": (lambda tmp, made: ["baselines", "--scenarios", "2", "--out", str(tmp / "out"),
                                                           "--human-share", "-0.5"], "human_share must be in [0, 1]"),
    "table VI share too large": (_yaml("evaluate:\n  human_shares: [0.2, 2.0]\n"),
                                 "human_shares must be a non-empty list of distinct values in [0, 1]"),
    "table VI share twice": (_yaml("evaluate:\n  human_shares: [0.2, 0.2]\n"), "distinct values"),
    "an expert that commands every vehicle": (_yaml("scenario:\n  human_share: 0.3\ndagger:\n  rounds: 1\n"),
                                              "dagger.expert 'aim-replan' plans for commanded vehicles alone"),
    "table VI sigma negative": (_yaml("evaluate:\n  human_sigma: -0.1\n"), "human_sigma must be in [0, 1]"),
    "human drivers beyond the bounds planned for": (_yaml("env:\n  vehicle:\n    emergency_decel_mps2: 9.0\n"),
                                                    "aim.human_accel_mps2 and aim.human_decel_mps2 (1.5, 4.5) must be "
                                                    "at least the human drivers'"),
    "entry faster than the limit": (_yaml("scenario:\n  entry_speed_mps: 20.0\n"),
                                    "scenario.entry_speed_mps (20.0) must be at most env.v_max_mps (13.89)"),
    "entries on one arm too close": (_yaml("scenario:\n  min_headway_s: 0.5\n"),
                                     "scenario.min_headway_s (0.5) is too short for entry_speed_mps 10.0"),
    "standing entries too close": (_yaml("scenario:\n  entry_speed_mps: 0.0\n"), "use at least 2.80 s"),
    "an expert beyond its vehicles": (_yaml("dataset:\n  expert: optimal\n  episodes: 4\nscenario:\n  n_vehicles: 10\nmodel:\n"
                                            "  n_slots: 10\nbc:\n  n_slots: 10\n"),
                                      "dataset.expert 'optimal' drives at most 8 vehicles, got scenario.n_vehicles 10"),
    "optimal with human drivers": (_simulate("--controller", "optimal", "--human-share", "0.5"),
                                   "controller 'optimal' cannot run with human drivers"),
    "ensemble weight inf": (_simulate("--controller", "aim", "--ensemble-age-weight", "inf"),
                            "--ensemble-age-weight: must be a finite number"),
    "workers zero": (_simulate("--controller", "aim", "--workers", "0"), "--workers must be >= 1"),
    "unknown backend": (_simulate("--controller", "aim", "--backend", "slurm"), "invalid choice: 'slurm'"),
    "learning rate nan": (_yaml("train:\n  learning_rate: .nan\n"), "train.learning_rate: expected a finite number"),
    "target return nan in yaml": (_yaml("evaluate:\n  target_return: .inf\n"), "evaluate.target_return: expected a finite"),
    # sizes that cannot be bounded
    "scenarios beyond the limit": (_simulate("--controller", "aim", "--scenarios", "1000000000000"),
                                   "at most 10,000,000, got 1,000,000,000,000"),
    "episodes beyond the limit": (lambda t, m: ["generate", "--config", str(m / "tiny.yaml"), "--episodes",
                                                "1000000000000", "--out", str(t / "out"), "--no-progress"],
                                  "--episodes must be at least 1 and at most 10,000,000"),
    "dataset beyond the limit": (_yaml("dataset:\n  collision_free_per_combination: 1000000000000\n"),
                                 "episodes, more than the limit"),
    "batch beyond the limit": (_yaml("train:\n  batch_size: 1000000000\n"), "train.batch_size must be at most"),
    "evaluation beyond the limit": (_yaml("evaluate:\n  scenarios: 1000000000000\n"), "scenarios must be at most"),
    # learned rows and AIM's offers
    "behaviour cloning first": (_yaml("evaluate:\n  dt_controllers: [bc, dt]\n"),
                                "the first, 'bc', must be built from the Decision Transformer"),
    "no history for bc": (_yaml("bc:\n  history_steps: 0\n"), "bc.history_steps must be >= 1"),
    "arrival faster than the limit": (_yaml("aim:\n  arrival_speed_fractions: [1.5]\n"),
                                      "aim.arrival_speed_fractions must be a non-empty list of values in (0, 1]"),
    "no filter offers": (_yaml("filter:\n  arrival_speed_fractions: []\n"),
                         "filter.arrival_speed_fractions must be a non-empty list of values in (0, 1]"),
    "filter hold speeds of zero": (_yaml("filter:\n  offer_speed_step_mps: 0\n"),
                                   "filter.offer_speed_step_mps must be > 0"),
    "selection from before the first": (_yaml("selection:\n  scenarios: 2\n  first_iteration: 0\n"),
                                        "selection.first_iteration must be >= 1"),
    # malformed files
    "binary yaml": (_binary_yaml, "not a text file"),
    "duplicate section": (_yaml("train:\n  iterations: 1\ntrain:\n  iterations: 2\n"), "duplicate key 'train'"),
    "name outside results": (_yaml("name: ../../x\n"), "name must be a plain name"),
    # damaged models
    "garbage safetensors": (_damaged_model(_garbage("model.safetensors")), "cannot be loaded"),
    "truncated safetensors": (_damaged_model(_truncate("model.safetensors")), "cannot be loaded"),
    "model.json without normaliser": (_damaged_model(_edit_json("model.json", lambda d: d.pop("normaliser"))),
                                      "cannot be loaded"),
    "model.json without n_layer": (_damaged_model(_edit_json("model.json", lambda d: d["model"].pop("n_layer"))),
                                   "cannot be loaded"),
    "model.json with an extra key": (_damaged_model(_edit_json("model.json", lambda d: d["model"].update(extra=1))),
                                     "cannot be loaded"),
    "more vehicles than slots": (_damaged_model(lambda f: None, "--vehicles", "8"), "has 5 vehicle slots"),
    # damaged datasets and runs
    "manifest without shards": (_damaged_dataset(_edit_json("manifest.json", lambda d: d.pop("shards"))),
                                "manifest.json"),
    "manifest without a checksum": (_damaged_dataset(_edit_json("manifest.json",
                                                                lambda d: d["shards"][0].pop("checksum"))),
                                    "manifest.json"),
    "corrupt run.json": (_damaged_dataset(lambda f: (f / "run.json").write_text("{not json"), "generate"),
                         "run.json"),
    "checkpoint without iterations_done": (_damaged_run(_edit_json("model.json", lambda d: d.pop("iterations_done"))),
                                           "is damaged"),
    # where things are written
    "output under /proc": (_simulate("--controller", "aim", "--out", "/proc/intersect"), "cannot create output folder"),
    "output is /proc": (_simulate("--controller", "aim", "--out", "/proc"), "output folder /proc is not writable"),
    "net cache is a file": (_cache_is_a_file, "net cache"),
}
FRESH_PROCESS = {"net cache is a file"}
"""Cases run as a new process: this one's SUMO session, once made, no longer asks for the net."""


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_input_is_one_line_and_changes_nothing(case, made, tmp_path, monkeypatch):
    setup, message = CASES[case]
    monkeypatch.setenv("INTERSECT_CACHE_DIR", str(tmp_path / "cache"))
    args = setup(tmp_path, made)
    before, made_before = _snapshot(tmp_path), _snapshot(made)
    done = intersect(*args) if case in FRESH_PROCESS else intersect_here(*args)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert len(lines) == 1 and lines[0].startswith("intersect: error:") and message in lines[0], done.stderr
    assert "Traceback" not in done.stderr
    assert _snapshot(tmp_path) == before and _snapshot(made) == made_before
    assert not (tmp_path / "out").exists()
