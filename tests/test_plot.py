"""recipes/plot.py: learning curves from run directories."""

import importlib.util
import pathlib

import pytest

from pddm_torchrl.loop import write_metrics_csv

PLOT = pathlib.Path(__file__).resolve().parents[1] / "recipes" / "plot.py"


@pytest.fixture(scope="module")
def plot():
    spec = importlib.util.spec_from_file_location("plot_recipe", PLOT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fake_run(path: pathlib.Path, with_length: bool = True) -> pathlib.Path:
    path.mkdir()
    rows = [
        {"env_steps": 100 * i, "episode_reward": i, "success_rate": i / 3, "drop_rate": 1 - i / 3}
        | ({"episode_length": 10 * i} if with_length else {})
        for i in range(1, 4)
    ]
    write_metrics_csv(path / "metrics.csv", rows)
    return path


def test_plots_chosen_panels_of_several_runs(plot, tmp_path):
    runs = [fake_run(tmp_path / "a"), fake_run(tmp_path / "b")]
    out = tmp_path / "curve.png"
    plot.plot_runs(runs, out, panels=("episode_reward", "episode_length", "drop_rate"))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_panel_and_missing_column_are_named(plot, tmp_path):
    run = fake_run(tmp_path / "old", with_length=False)
    with pytest.raises(ValueError, match="Unknown panels \\['return'\\]"):
        plot.plot_runs([run], tmp_path / "x.png", panels=("return",))
    with pytest.raises(KeyError, match="no column \\['episode_length'\\]"):
        plot.plot_runs([run], tmp_path / "x.png", panels=("episode_length",))
