"""Choosing a run's model among its iterations by closed-loop validation."""
from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest
import torch
from safetensors.torch import load_file

from dt.train import load_model
from experiments.config import load_experiment
from experiments.generate import generate
from experiments.selection import SelectionConfig, best_iteration, default_target_return, pooled, scale_of
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig, make_scenario
from tests.cli import intersect_here
from tests.dt.test_rollout import CONFIG as TINY

CONFIG = TINY.replace("iterations: 1", "iterations: 3").replace("steps_per_iteration: 30", "steps_per_iteration: 10") + """selection:
  scenarios: 4
  batch: 2
"""


def test_the_lowest_collision_rate_wins_then_the_shortest_episodes_then_the_earliest():
    rows = [{"iteration": 1, "collision_rate": 0.5, "mean_length_s": 10.0},
            {"iteration": 2, "collision_rate": 0.25, "mean_length_s": 20.0},
            {"iteration": 3, "collision_rate": 0.25, "mean_length_s": 19.0},
            {"iteration": 4, "collision_rate": 0.25, "mean_length_s": 19.0}]
    assert best_iteration(rows)["iteration"] == 3
    assert best_iteration(rows[:2])["iteration"] == 2
    with pytest.raises(ConfigError, match="selection.scenarios"):
        SelectionConfig(scenarios=-1)


def test_finalists_are_judged_on_both_rounds_together():
    rows = [{"iteration": 1, "collision_rate": 0.05, "mean_length_s": 20.0,
             "final": {"scenarios": 300, "collision_rate": 0.15, "mean_length_s": 21.0}},
            {"iteration": 2, "collision_rate": 0.10, "mean_length_s": 22.0,
             "final": {"scenarios": 300, "collision_rate": 0.10, "mean_length_s": 22.0}}]
    both = [pooled(r, 100) for r in rows]
    assert both[0]["collision_rate"] == pytest.approx((5 + 45) / 400)
    assert both[0]["mean_length_s"] == pytest.approx((2000 + 6300) / 400)
    assert best_iteration(rows)["iteration"] == 1 and best_iteration(both)["iteration"] == 2
    for bad in ({"finalists": -1}, {"finalists": 2, "finalist_scenarios": 0}):
        with pytest.raises(ConfigError, match="selection.finalist"):
            SelectionConfig(scenarios=10, **bad)
    with pytest.raises(ConfigError, match="needs selection.scenarios"):
        SelectionConfig(finalists=2)


def test_validation_scenarios_are_neither_training_nor_test_scenarios():
    cfg = ScenarioConfig()
    validation = [make_scenario("four_way", cfg, "validation", 0, i).vehicles for i in range(20)]
    for stream in ("train", "test"):
        assert all(make_scenario("four_way", cfg, stream, 0, i).vehicles != v for i, v in enumerate(validation))


@pytest.fixture(scope="module")
def selected(tmp_path_factory):
    folder = tmp_path_factory.mktemp("selection")
    cfg = folder / "tiny.yaml"
    cfg.write_text(CONFIG)
    generate(load_experiment(cfg), folder / "data", episodes=12, workers=1, progress=False)
    run = folder / "run"
    done = intersect_here("train", "--config", str(cfg), "--dataset", str(folder / "data"), "--out", str(run),
                          "--no-progress", "--workers", "2")
    assert done.returncode == 0, done.stderr
    return folder, cfg, run, done.stdout


def test_every_iteration_is_driven_and_the_best_becomes_the_runs_model(selected, tmp_path):
    folder, _, run, stdout = selected
    record = json.loads((run / "selection.json").read_text())
    assert [r["iteration"] for r in record["rows"]] == [1, 2, 3]
    chosen = record["selected"]
    assert chosen == best_iteration(record["rows"])["iteration"]
    assert f"model in {run / 'selected'}" in stdout and f"iteration {chosen})" in stdout
    kept = load_file(run / "iterations" / f"{chosen:02d}" / "model.safetensors")
    model, _, info = load_model(run)
    assert all(torch.equal(kept[k], v) for k, v in model.state_dict().items())
    last = load_file(run / "checkpoint" / "model.safetensors")
    assert all(torch.equal(last[k], load_file(run / "iterations" / "03" / "model.safetensors")[k]) for k in last)
    # a row is what `intersect simulate` measures for that iteration's model on the validation stream
    row = record["rows"][1]
    done = intersect_here("simulate", "--controller", "dt", "--model", str(run / "iterations" / "02"),
                          "--stream", "validation", "--scenarios", "4", "--batch", "2", "--workers", "1",
                          "--no-progress", "--out", str(tmp_path / "eval"))
    assert done.returncode == 0, done.stderr
    episodes = pd.read_csv(tmp_path / "eval" / "episodes.csv")
    assert episodes["collision"].mean() == pytest.approx(row["collision_rate"])
    assert episodes["length_s"].mean() == pytest.approx(row["mean_length_s"])


@pytest.mark.slow
def test_a_rerun_measures_nothing_again_and_a_longer_run_only_the_new_iteration(selected, tmp_path):
    folder, cfg, original, _ = selected
    run = tmp_path / "run"  # a copy: the other tests see the module's run as it was made
    shutil.copytree(original, run)
    again = intersect_here("train", "--config", str(cfg), "--dataset", str(folder / "data"), "--out",
                           str(run), "--no-progress", "--workers", "1")
    assert again.returncode == 0, again.stderr
    assert "selection: iteration" not in again.stdout
    longer = folder / "longer.yaml"
    longer.write_text(CONFIG.replace("iterations: 3", "iterations: 4"))
    done = intersect_here("train", "--config", str(longer), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "1")
    assert done.returncode == 0, done.stderr
    assert "iteration 4/4" in done.stdout and "iteration 1/4" not in done.stdout
    record = json.loads((run / "selection.json").read_text())
    assert [r["iteration"] for r in record["rows"]] == [1, 2, 3, 4]
    assert record["selected"] == best_iteration(record["rows"])["iteration"]
    # selection turned off: the run's model is its last weights again; on again: nothing re-measured
    off = folder / "off.yaml"
    off.write_text(longer.read_text().replace("selection:\n  scenarios: 4", "selection:\n  scenarios: 0"))
    done = intersect_here("train", "--config", str(off), "--dataset", str(folder / "data"), "--out", str(run),
                          "--no-progress", "--workers", "1")
    assert done.returncode == 0, done.stderr
    model, _, _ = load_model(run)
    last = load_file(run / "checkpoint" / "model.safetensors")
    assert not (run / "selected").exists() and all(torch.equal(last[k], v) for k, v in model.state_dict().items())
    done = intersect_here("train", "--config", str(longer), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "1")
    assert done.returncode == 0 and "selection: iteration" not in done.stdout and (run / "selected").is_dir()


def test_selection_with_dagger_is_one_line(selected, tmp_path):
    folder, _, _, _ = selected
    both = tmp_path / "both.yaml"
    both.write_text(CONFIG + "dagger:\n  rounds: 1\n")
    done = intersect_here("train", "--config", str(both), "--dataset", str(folder / "data"), "--out",
                          str(tmp_path / "run"), "--no-progress", "--workers", "1")
    assert done.returncode == 2 and "selection and dagger cannot be combined" in done.stderr
    assert done.stderr.count("\n") == 1


def test_a_run_that_kept_no_iterations_is_refused_by_selection(selected, tmp_path):
    folder, _, _, _ = selected
    plain = tmp_path / "plain.yaml"
    plain.write_text(TINY.replace("iterations: 1", "iterations: 2").replace("steps_per_iteration: 30",
                                                                           "steps_per_iteration: 5"))
    run = tmp_path / "run"
    assert intersect_here("train", "--config", str(plain), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress").returncode == 0
    with_selection = tmp_path / "with.yaml"
    with_selection.write_text(plain.read_text() + "selection:\n  scenarios: 2\n  batch: 2\n")
    done = intersect_here("train", "--config", str(with_selection), "--dataset", str(folder / "data"),
                          "--out", str(run), "--no-progress", "--workers", "1")
    assert done.returncode == 2 and "no model kept for iteration 1" in done.stderr
    assert done.stderr.count("\n") == 1


@pytest.mark.slow
def test_finalists_drive_more_scenarios_and_the_best_over_both_rounds_is_the_model(selected, tmp_path):
    folder, _, original, _ = selected
    run = tmp_path / "run"
    shutil.copytree(original, run)
    first = {r["iteration"]: r for r in json.loads((run / "selection.json").read_text())["rows"]}
    final = tmp_path / "final.yaml"
    assert sorted(first) == [1, 2, 3]  # the module's run as it was made
    final.write_text(CONFIG + "  finalists: 2\n  finalist_scenarios: 3\n")
    done = intersect_here("train", "--config", str(final), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "2")
    assert done.returncode == 0, done.stderr
    assert "selection: iteration" not in done.stdout  # the first round is kept
    assert done.stdout.count("selection: finalist iteration") == 2
    record = json.loads((run / "selection.json").read_text())
    rows = {r["iteration"]: r for r in record["rows"]}
    finalists = sorted(first.values(), key=lambda r: (r["collision_rate"], r["mean_length_s"], r["iteration"]))[:2]
    assert sorted(i for i, r in rows.items() if "final" in r) == sorted(r["iteration"] for r in finalists)
    assert all(rows[i]["collision_rate"] == first[i]["collision_rate"] for i in rows)
    assert record["selected"] == best_iteration([pooled(rows[r["iteration"]], 4) for r in finalists])["iteration"]
    # a finalist's second round is what `intersect simulate` measures on validation seed 1
    it = finalists[1]["iteration"]
    done = intersect_here("simulate", "--controller", "dt", "--model", str(run / "iterations" / f"{it:02d}"),
                          "--stream", "validation", "--seed", "1", "--scenarios", "3", "--batch", "2",
                          "--workers", "1", "--no-progress", "--out", str(tmp_path / "eval"))
    assert done.returncode == 0, done.stderr
    episodes = pd.read_csv(tmp_path / "eval" / "episodes.csv")
    assert episodes["collision"].mean() == pytest.approx(rows[it]["final"]["collision_rate"])
    assert episodes["length_s"].mean() == pytest.approx(rows[it]["final"]["mean_length_s"])
    kept = load_file(run / "iterations" / f"{record['selected']:02d}" / "model.safetensors")
    model, _, _ = load_model(run)
    assert all(torch.equal(kept[k], v) for k, v in model.state_dict().items())
    again = intersect_here("train", "--config", str(final), "--dataset", str(folder / "data"), "--out",
                           str(run), "--no-progress", "--workers", "1")
    assert again.returncode == 0 and "selection:" in again.stdout and "finalist iteration" not in again.stdout


@pytest.mark.slow
def test_return_to_go_scales_are_candidates_and_the_chosen_one_goes_with_the_model(selected, tmp_path):
    folder, _, original, _ = selected
    run = tmp_path / "run"
    shutil.copytree(original, run)
    first = {r["iteration"]: r for r in json.loads((run / "selection.json").read_text())["rows"]}
    n, default = len(first), default_target_return(run / "iterations" / "01")
    base = CONFIG.replace("iterations: 3", f"iterations: {n}")
    half = tmp_path / "half.yaml"
    half.write_text(base + "  target_return_scales: [0.5]\n")
    done = intersect_here("train", "--config", str(half), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "2")
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("at 0.5 x the default return-to-go: collision rate") == n
    record = json.loads((run / "selection.json").read_text())
    assert record["target_return_scale"] == 0.5 and record["target_return"] == pytest.approx(0.5 * default)
    _, norm, _ = load_model(run)
    assert norm.target_return == pytest.approx(0.5 * default)
    # a row at 0.5 is what `intersect simulate` measures with that initial return-to-go
    row = next(r for r in record["rows"] if r["iteration"] == 2 and scale_of(r) == 0.5)
    done = intersect_here("simulate", "--controller", "dt", "--model", str(run / "iterations" / "02"),
                          "--stream", "validation", "--scenarios", "4", "--batch", "2", "--workers", "1",
                          "--no-progress", "--target-return", str(0.5 * default), "--out",
                          str(tmp_path / "eval"))
    assert done.returncode == 0, done.stderr
    episodes = pd.read_csv(tmp_path / "eval" / "episodes.csv")
    assert episodes["collision"].mean() == pytest.approx(row["collision_rate"])
    assert episodes["length_s"].mean() == pytest.approx(row["mean_length_s"])
    # both scales: every pair was measured already, and the choice is the best of all of them
    both = tmp_path / "both.yaml"
    both.write_text(base + "  target_return_scales: [0.5, 1.0]\n")
    done = intersect_here("train", "--config", str(both), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "1")
    assert done.returncode == 0 and "selection: iteration" not in done.stdout, done.stderr
    record = json.loads((run / "selection.json").read_text())
    pairs = sorted((r["iteration"], scale_of(r)) for r in record["rows"])
    assert pairs == [(i, x) for i in range(1, n + 1) for x in (0.5, 1.0)]
    at_default = [r for r in record["rows"] if scale_of(r) == 1.0]
    assert all(r["collision_rate"] == first[r["iteration"]]["collision_rate"] for r in at_default)
    best = best_iteration(record["rows"])
    assert (record["selected"], record["target_return_scale"]) == (best["iteration"], scale_of(best))
    _, norm, _ = load_model(run)
    assert norm.target_return == pytest.approx(scale_of(best) * default)
    for bad in ((), (0.0,), (1.0, 1.0)):
        with pytest.raises(ConfigError, match="selection.target_return_scales"):
            SelectionConfig(scenarios=4, target_return_scales=bad)


def test_iterations_before_first_iteration_are_not_candidates(selected, tmp_path):
    folder, _, original, _ = selected
    run = tmp_path / "run"
    shutil.copytree(original, run)
    rows = json.loads((run / "selection.json").read_text())["rows"]
    for first in (3, 2):
        late = tmp_path / f"from-{first}.yaml"
        late.write_text(CONFIG + f"  first_iteration: {first}\n")
        done = intersect_here("train", "--config", str(late), "--dataset", str(folder / "data"), "--out",
                              str(run), "--no-progress", "--workers", "1")
        assert done.returncode == 0 and "selection: iteration" not in done.stdout, done.stderr
        record = json.loads((run / "selection.json").read_text())
        assert record["selected"] == best_iteration([r for r in rows if r["iteration"] >= first])["iteration"]
        kept = load_file(run / "iterations" / f"{record['selected']:02d}" / "model.safetensors")
        model, _, _ = load_model(run)
        assert all(torch.equal(kept[k], v) for k, v in model.state_dict().items())
    with pytest.raises(ConfigError, match="selection.first_iteration"):
        SelectionConfig(scenarios=4, first_iteration=0)
    beyond = tmp_path / "beyond.yaml"
    beyond.write_text(CONFIG + "  first_iteration: 4\n")
    with pytest.raises(ConfigError, match=r"selection.first_iteration \(4\) exceeds train.iterations \(3\)"):
        load_experiment(beyond)
    done = intersect_here("train", "--config", str(beyond), "--dataset", str(folder / "data"), "--out",
                          str(run), "--no-progress", "--workers", "1")
    assert done.returncode != 0 and "selection.first_iteration (4) exceeds" in done.stderr
