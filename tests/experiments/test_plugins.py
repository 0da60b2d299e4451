"""A user's own controller, with no edit to the suite: by `package.module:Class` and by entry point.
The controller is the example of docs/controllers.md, read from the page as a user would copy it."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from experiments import cli
from tests.cli import console_script, intersect

pytestmark = pytest.mark.sumo

DOC = Path(__file__).resolve().parents[2] / "docs" / "controllers.md"


def example_source() -> str:
    """The first Python block after the page's 'An example plug-in' heading."""
    text = DOC.read_text()
    section = text[text.index("## An example plug-in"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def write_example(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cautious.py").write_text(example_source())
    return folder


@pytest.mark.slow
def test_a_plugin_by_module_path_runs_alone_and_filtered_from_the_working_folder(tmp_path):
    write_example(tmp_path)
    for name in ("cautious:Cautious", "cautious:Cautious+filter"):
        out = tmp_path / name.replace(":", "-")
        # the console script, run where the user keeps the file: its folder is not on the path otherwise
        done = subprocess.run([console_script(), "simulate", "--controller", name, "--scenarios", "6", "--workers",
                               "2", "--out", str(out), "--no-progress"], cwd=tmp_path, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        episodes = pd.read_csv(out / "episodes.csv")
        assert list(episodes["scenario"]) == list(range(6)) and set(episodes["controller"]) == {name}
        assert (episodes["vehicles_entered"] > 0).all() and episodes["max_abs_accel_mps2"].max() <= 1.5 + 1e-9
    # its own commands drove: entering at 10 m/s, it only ever brakes towards 8 m/s, at 1 m/s^2
    alone = pd.read_csv(tmp_path / "cautious-Cautious" / "episodes.csv")
    assert alone["max_abs_accel_mps2"].between(0.5, 1.0 + 1e-6).all()
    filtered = pd.read_csv(tmp_path / "cautious-Cautious+filter" / "episodes.csv")
    assert filtered["collisions"].sum() == 0 and filtered["interventions"].notna().all()


def test_an_installed_package_registers_its_controllers_by_entry_point(tmp_path):
    site = write_example(tmp_path / "site")
    info = site / "cautious_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: cautious-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[intersect.controllers]\ncautious = cautious:Cautious\n")
    help_text = intersect("simulate", "--help", pythonpath=site)
    assert help_text.returncode == 0 and "cautious" in help_text.stdout
    out = tmp_path / "out"
    done = intersect("simulate", "--controller", "cautious+filter", "--scenarios", "3", "--workers", "1",
                     "--out", str(out), "--no-progress", pythonpath=site)
    assert done.returncode == 0, done.stderr
    episodes = pd.read_csv(out / "episodes.csv")
    assert set(episodes["controller"]) == {"cautious+filter"} and episodes["collisions"].sum() == 0


@pytest.mark.parametrize("name, message", [
    ("no_such_module:Thing", "controller 'no_such_module:Thing' cannot be loaded: No module named 'no_such_module'"),
    ("cautious:Missing", "controller 'cautious:Missing' cannot be loaded"),
    ("os:getcwd", "controller 'os:getcwd' is not a controller class"),
    ("sumo-tls+filter", "leaves the driving to SUMO"),
])
def test_a_plugin_that_cannot_be_used_is_one_line(tmp_path, monkeypatch, capsys, name, message):
    monkeypatch.chdir(write_example(tmp_path))
    code = cli.main(["simulate", "--controller", name, "--scenarios", "2", "--out", str(tmp_path / "out"),
                     "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "out").exists()
