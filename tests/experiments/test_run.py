"""`intersect run`: every experiment file end to end at a tiny budget, stage reuse, and user errors."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import torch
import yaml

from dt.model import DecisionTransformer
from experiments import cli
from experiments.config import load_experiment
from experiments.tables import TABLES
from sumo_bridge.sumo_home import binary, sumo_home
from tests.cli import intersect, intersect_here

pytestmark = pytest.mark.sumo

EXPERIMENTS = sorted(Path("experiments").glob("*.yaml"))
TINY = {"env": {"max_episode_s": 60.0}, "dataset": {"episodes": 36, "shard_episodes": 12},
        "model": {"n_layer": 1},
        "train": {"iterations": 1, "steps_per_iteration": 4, "batch_size": 4, "warmup_steps": 2, "torch_threads": 1},
        "dagger": {"episodes": 3, "steps": 2, "batch": 3},
        "evaluate": {"scenarios": 2, "batch": 2, "continuous_episodes": 1, "continuous_s": 30.0,
                     "human_shares": [0.5, 1.0]}}
TINY_IF_THERE = {"selection": {"scenarios": 3, "batch": 3, "finalist_scenarios": 3, "first_iteration": 1}}


def tiny_copy(source: Path, folder: Path, **extra: dict) -> Path:
    """The experiment file with its budgets (dataset size, model depth, training steps, scenarios, the
    episode limit that a barely trained model's stuck episodes run to) cut down; the model keeps its
    width, context and heads."""
    data = yaml.safe_load(source.read_text()) or {}
    for section, values in [*TINY.items(), *extra.items()]:
        data.setdefault(section, {}).update(values)
    for section, values in TINY_IF_THERE.items():
        if section in data:
            data[section].update(values)
    path = folder / source.name
    path.write_text(yaml.safe_dump(data))
    return path


def run(config: Path, out: Path, plugins: Path | None = None) -> subprocess.CompletedProcess:
    """`intersect run` in this process (a fresh one would import torch and matplotlib again for each
    call), with `plugins` first on the import path for the call."""
    with pytest.MonkeyPatch.context() as patch:
        if plugins is not None:
            patch.syspath_prepend(str(plugins))
        done = intersect_here("run", str(config), "--out", str(out), "--workers", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    return done


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_experiment_file_loads_and_validates(path):
    cfg = load_experiment(path)
    assert cfg.name == path.stem and cfg.evaluate.tables
    # the end-to-end runs cut the depth: the file's own model is built and run here, one window
    m, k = DecisionTransformer(cfg.model).eval(), cfg.model.context_k
    with torch.no_grad():
        pred = m(torch.zeros(1, k, 1), torch.zeros(1, k, cfg.model.input_dim), torch.zeros(1, k, cfg.model.n_slots),
                 torch.arange(k)[None])
    assert pred.shape[:2] == (1, k) and torch.isfinite(pred).all() and pred.abs().max() <= 1.5


@pytest.mark.slow
@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_experiment_runs_end_to_end_at_a_tiny_budget(path, tmp_path, request):
    if path.name == "quick.yaml":  # the module's run of it, with the plug-in among its baselines
        config, out, _ = request.getfixturevalue("quick_run")
        stdout = (out.parent / "stdout.txt").read_text()
    else:  # one collision share, and the file's own tables or else Table I: the quick run has every table
        tables = load_experiment(path).evaluate.tables
        own = {"tables": list(tables)} if set(tables) != set(TABLES) else {"tables": ["I"]}
        config = tiny_copy(path, tmp_path, evaluate={"collision_shares": [0.1], **own})
        out = tmp_path / "results"
        stdout = run(config, out).stdout
    cfg = load_experiment(path if path.name == "quick.yaml" else config)
    for table in cfg.evaluate.tables:
        frame = pd.read_csv(out / f"table_{table}.csv")
        assert len(frame) > 0 and f"Table {table}:" in stdout
    summary = (out / "summary.md").read_text()
    assert all(f"## Table {t}:" in summary for t in cfg.evaluate.tables)
    assert (out / "model" / "checkpoint" / "model.safetensors").is_file()
    assert (out / "model" / "selected" / "model.json").is_file() == (cfg.selection.scenarios > 0)
    if cfg.selection.scenarios:  # the choice is in the account of the run, each candidate only on the terminal
        assert "- selection: the model of iteration" in summary and "selection: iteration" not in summary
    assert (out / "training_loss.png").is_file()
    if "I" in cfg.evaluate.tables:
        t1 = pd.read_csv(out / "table_I.csv")
        assert sorted(t1.loc[t1["controller"] == "dt", "collision_share"]) == sorted(cfg.evaluate.collision_shares)
        assert set(cfg.evaluate.baselines) <= set(t1["controller"])
        filtered = t1[t1["controller"] == "dt+filter"]  # beside every dt row, on the same scenarios
        assert sorted(filtered["collision_share"]) == sorted(cfg.evaluate.collision_shares)
        assert (filtered["collision_rate"] == 0).all() and filtered["interventions"].between(0, 1).all()
        assert t1.loc[t1["controller"] == "aim", "interventions"].isna().all()
        cloned = t1[t1["controller"] == "bc"]  # behaviour cloning beside every DT, on its data
        assert sorted(cloned["collision_share"]) == sorted(cfg.evaluate.collision_shares)
        assert (out / "model" / "bc" / "checkpoint" / "model.json").is_file()
        assert "- model-bc: trained on " in summary
    if "IV" in cfg.evaluate.tables:
        t4 = pd.read_csv(out / "table_IV.csv")
        assert {"collisions_per_vehicle", "collisions_per_5_vehicles"} <= set(t4.columns)
        assert {"dt+filter", "bc"} <= set(t4["controller"])
    if "II" in cfg.evaluate.tables:
        assert (out / "fig3_loss.png").is_file() and list((out / "fcd").glob("*.sumocfg"))
    if "VI" in cfg.evaluate.tables:
        t6 = pd.read_csv(out / "table_VI.csv")
        assert sorted(set(t6["human_share"])) == [0.5, 1.0] and "collision_with_human" in t6
        assert "optimal" not in set(t6["controller"])  # its schedule commands every vehicle
        everyone = t6[t6["human_share"] == 1.0].set_index("controller")["avg_length_s"]
        assert everyone["aim"] == everyone["dt"] == everyone["sumo-priority"]  # nobody left to command
        alone = t6[t6["human_share"] == 1.0]
        assert alone["delay_automated_s"].isna().all() and (alone["delay_human_s"] == alone["mean_delay_s"]).all()
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert resolved["evaluate"]["scenarios"] == 2 and resolved["model"] == json.loads(
        json.dumps(resolved["model"]))


PLUGIN = "cautious:Cautious"
"""The example controller of docs/controllers.md, a baseline of the quick run with no edit to the suite."""


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The quick experiment at a tiny budget, with the docs' plug-in controller among its baselines (its
    printout in `stdout.txt` beside the results). Tests that run again work on a copy (`quick`), so none
    sees what another changed."""
    from tests.experiments.test_plugins import write_example

    folder = tmp_path_factory.mktemp("quick")
    plugins = write_example(folder / "plugins")
    baselines = [*load_experiment("experiments/quick.yaml").evaluate.baselines, PLUGIN, PLUGIN + "+filter"]
    config = tiny_copy(Path("experiments/quick.yaml"), folder, evaluate={
        "scenarios": 2, "batch": 2, "baselines": baselines})
    out = folder / "results"
    (folder / "stdout.txt").write_text(run(config, out, plugins).stdout)
    return config, out, plugins


@pytest.fixture
def quick(quick_run, tmp_path):
    config, out, plugins = quick_run
    copy = tmp_path / "results"
    shutil.copytree(out, copy)
    return config, copy, plugins


@pytest.mark.slow
def test_a_plugin_controller_is_a_row_of_every_table_like_a_built_in(quick_run):
    _, out, _ = quick_run
    for table in ("I", "III", "IV", "V"):
        rows = set(pd.read_csv(out / f"table_{table}.csv")["controller"])
        assert {PLUGIN, PLUGIN + "+filter"} <= rows, table
    t1 = pd.read_csv(out / "table_I.csv").set_index("controller")
    assert t1.loc[PLUGIN + "+filter", "collision_rate"] == 0 and t1.loc[PLUGIN + "+filter", "interventions"] > 0
    assert len(pd.read_csv(out / "episodes" / f"test-{PLUGIN}.csv")) == 2


@pytest.mark.slow
def test_a_rerun_reuses_every_stage_and_gives_the_same_tables(quick, tmp_path):
    config, out, plugins = quick
    before = {p.name: p.read_bytes() for p in out.glob("table_*.csv")}
    model_time = (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns
    stages = json.loads((out / "stages.json").read_text())
    done = run(config, out, plugins)
    assert "## This run" not in (out / "summary.md").read_text()  # nothing was made again
    assert {p.name: p.read_bytes() for p in out.glob("table_*.csv")} == before
    assert (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns == model_time
    assert json.loads((out / "stages.json").read_text()) == stages
    assert done.stdout


@pytest.mark.slow
def test_a_changed_evaluation_reruns_those_evaluations_only(quick, tmp_path):
    config, out, plugins = quick
    data = yaml.safe_load(config.read_text())
    data["evaluate"]["continuous_s"] = 20.0  # the continuous-flow runs of Table IV, nothing else
    changed = tmp_path / "quick.yaml"
    changed.write_text(yaml.safe_dump(data))
    model_time = (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns
    test_aim = (out / "episodes" / "test-aim.csv").read_bytes()
    run(changed, out, plugins)
    summary = (out / "summary.md").read_text()
    assert "episodes/continuous-aim: 1 episodes" in summary and "episodes/test-aim:" not in summary
    assert "- dataset:" not in summary and "model: trained on" not in summary
    assert (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns == model_time
    assert (out / "episodes" / "test-aim.csv").read_bytes() == test_aim
    assert "continuous, 20 s" in (out / "table_IV.csv").read_text()


@pytest.mark.slow
def test_after_a_code_change_the_evaluations_run_again_and_the_reused_dataset_and_model_are_named(quick, tmp_path):
    # the suite's source copied with one line added to the filter: other code, the same config
    config, out, plugins = quick
    tree = tmp_path / "tree"
    for package in ("aim", "dt", "experiments", "networks", "sumo_bridge"):
        shutil.copytree(package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    with open(tree / "aim" / "safety.py", "a") as f:
        f.write("# another version of the filter\n")
    model_time = (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns
    before = json.loads((out / "stages.json").read_text())
    table_one = tmp_path / "table_one.yaml"  # Table I's evaluations suffice, and the dataset and models stay
    data = yaml.safe_load(config.read_text())
    data["evaluate"]["tables"] = ["I"]
    table_one.write_text(yaml.safe_dump({**data, "name": config.stem}))
    done = intersect("run", str(table_one), "--out", str(out), "--workers", "1", "--quiet", cwd=tree,
                     pythonpath=plugins)
    assert done.returncode == 0, done.stderr
    summary, after = (out / "summary.md").read_text(), json.loads((out / "stages.json").read_text())
    assert f"dataset: reused, made by other code ({before['code:dataset']})" in summary
    assert "model: reused, made by other code" in summary and "model: trained on" not in summary
    assert (out / "model" / "checkpoint" / "model.safetensors").stat().st_mtime_ns == model_time
    assert "episodes/test-aim: 2 episodes" in summary and "- episodes/test-dt+filter-collision-" in summary
    assert after["code:episodes/test-aim"] != before["code:episodes/test-aim"] == before["code:dataset"]
    assert after["code:dataset"] == before["code:dataset"]  # what was reused keeps the code that made it


@pytest.mark.slow
def test_the_model_of_a_run_drives_simulate(quick_run, tmp_path):
    _, out, _ = quick_run
    done = intersect("simulate", "--controller", "dt", "--model", str(out / "model"), "--scenarios", "2",
                     "--batch", "2", "--workers", "1", "--out", str(tmp_path / "sim"), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert len(pd.read_csv(tmp_path / "sim" / "episodes.csv")) == 2


def test_intersect_train_makes_the_model_of_the_run(quick_run, tmp_path):
    config, out, _ = quick_run
    done = intersect_here("train", "--config", str(config), "--dataset", str(out / "dataset"), "--out",
                          str(tmp_path / "run"), "--workers", "1", "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "collision episodes (evaluate.model_share 0.1)" in done.stdout
    ours = sorted((tmp_path / "run").rglob("*.safetensors"))
    theirs = sorted(p for p in (out / "model").rglob("*.safetensors") if "bc" not in p.relative_to(out / "model").parts)
    assert ours and [p.relative_to(tmp_path / "run") for p in ours] == [p.relative_to(out / "model") for p in theirs]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(ours, theirs))


@pytest.mark.slow
def test_the_fcd_files_replay_the_episode_in_sumo(quick_run, tmp_path):
    _, out, _ = quick_run
    cfg = sorted((out / "fcd").glob("*.sumocfg"))[0]
    replay = tmp_path / "replay.xml"
    done = subprocess.run([str(binary("sumo")), "-c", cfg.name, "--fcd-output", str(replay), "--no-step-log",
                           "--no-warnings"], cwd=cfg.parent, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "SUMO_HOME": str(sumo_home())})
    assert done.returncode == 0, done.stderr
    recorded = fcd_positions(cfg.with_name(cfg.name.replace(".sumocfg", ".fcd.xml")))
    replayed = fcd_positions(replay)
    assert set(v for _, v in replayed) == set(v for _, v in recorded)
    # every recorded position is replayed at the same time, to the file's 0.01 m
    common = set(recorded) & set(replayed)
    assert len(common) >= 0.9 * len(recorded)
    assert max(max(abs(a - b) for a, b in zip(recorded[k], replayed[k])) for k in common) <= 0.011


def fcd_positions(path: Path) -> dict[tuple[str, str], tuple[float, float]]:
    import xml.etree.ElementTree as ET

    out = {}
    for step in ET.parse(path).getroot().iter("timestep"):
        for v in step.iter("vehicle"):
            out[(f"{float(step.get('time')):.2f}", v.get("id"))] = (float(v.get("x")), float(v.get("y")))
    return out


@pytest.mark.parametrize("content, expected", [
    ("evaluate:\n  tabels: [I]\n", "evaluate.tabels: unknown key"),
    ("evaluate:\n  scenarios: many\n", "evaluate.scenarios: expected int"),
    ("evaluate:\n  tables: [VII]\n", "unknown table 'VII'"),
    ("evaluate:\n  collision_shares: 0.1\n", "evaluate.collision_shares: expected a list of float"),
    ("evaluate:\n  baselines: [aim, fifo]\n", "unknown controller 'fifo'"),
    ("dataset:\n  collision_share: 0.05\n", "evaluate needs a collision share of 0.2"),
    ("model: [1, 2\n", "not valid YAML"),
    ("selection:\n  scenario: 100\n", "selection.scenario: unknown key"),
])
def test_a_malformed_experiment_is_one_line_and_writes_nothing(tmp_path, capsys, content, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    out = tmp_path / "results"
    assert cli.main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not out.exists()


def test_a_missing_experiment_file_is_one_line(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "results")]) == 2
    assert "experiment file not found" in capsys.readouterr().err
    assert not (tmp_path / "results").exists()


@pytest.mark.slow
def test_an_interrupted_run_resumes_without_redoing_finished_stages(tmp_path):
    import signal
    import time

    from tests.cli import intersect_in_background

    config = tiny_copy(Path("experiments/quick.yaml"), tmp_path,
                       train={"iterations": 3, "steps_per_iteration": 40},
                       evaluate={"scenarios": 2, "batch": 2, "collision_shares": [0.1], "tables": ["I"]})
    out = tmp_path / "results"
    proc = intersect_in_background("run", str(config), "--out", str(out), "--workers", "1", "--quiet")
    stages = out / "stages.json"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if stages.is_file() and json.loads(stages.read_text()).get("model", "").startswith("partial:"):
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads(stages.read_text())["model"].startswith("partial:")  # killed while training
    run(config, out)
    summary = (out / "summary.md").read_text()
    assert "- dataset:" not in summary and "model: trained on" in summary
    assert not json.loads(stages.read_text())["model"].startswith("partial:")
    assert len(pd.read_csv(out / "table_I.csv")) > 0
