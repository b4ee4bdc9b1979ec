"""Learning curves from run directories: pddm_torchrl.report and its front, recipes/plot.py."""

import pathlib
import subprocess
import sys

import pytest

from pddm_torchrl.loop import write_metrics_csv
from pddm_torchrl.report import plot_runs, read_metrics, run_summary

ROOT = pathlib.Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def fake_run(path: pathlib.Path, with_length: bool = True) -> pathlib.Path:
    path.mkdir()
    rows = [
        {"env_steps": 100 * i, "episode_reward": i, "success_rate": i / 3, "drop_rate": 1 - i / 3}
        | ({"episode_length": 10 * i} if with_length else {})
        for i in range(1, 4)
    ]
    write_metrics_csv(path / "metrics.csv", rows)
    return path


def test_plots_chosen_panels_of_several_runs(tmp_path):
    runs = [fake_run(tmp_path / "a"), fake_run(tmp_path / "b")]
    out = plot_runs(runs, tmp_path / "curve.png", panels=("episode_reward", "drop_rate"))
    assert out.read_bytes()[:8] == PNG


def test_unknown_panel_and_missing_column_are_named(tmp_path):
    run = fake_run(tmp_path / "old", with_length=False)
    with pytest.raises(ValueError, match="Unknown panels \\['return'\\]"):
        plot_runs([run], tmp_path / "x.png", panels=("return",))
    with pytest.raises(KeyError, match="no column 'episode_length'"):
        plot_runs([run], tmp_path / "x.png", panels=("episode_length",))


def test_evaluation_episodes_have_their_own_panels(tmp_path):
    run = fake_run(tmp_path / "a")
    with pytest.raises(KeyError, match="no column 'eval_success_rate'"):
        plot_runs([run], tmp_path / "x.png", panels=("eval_success_rate",))
    rows = [
        {"env_steps": 100 * i, "eval_success_rate": i / 3, "eval_tracking_error": 0.01 / i}
        for i in range(1, 4)
    ]
    write_metrics_csv(run / "metrics.csv", rows)
    out = plot_runs([run], tmp_path / "y.png", panels=("eval_success_rate", "eval_tracking_error"))
    assert out.read_bytes()[:8] == PNG


def test_success_by_goal_has_a_line_per_goal_and_nan_where_a_goal_was_not_met(tmp_path):
    run = fake_run(tmp_path / "cube")
    with pytest.raises(KeyError, match="no success_rate/<goal> columns"):
        plot_runs([run], tmp_path / "x.png", panels=("success_rate_by_goal",))
    rows = [
        {"env_steps": 100, "success_rate": 0.5, "success_rate/left_90": 0.5},
        {"env_steps": 200, "success_rate": 0.5, "success_rate/left_90": 0.0,
         "success_rate/up_45": 1.0},
    ]  # fmt: skip
    write_metrics_csv(run / "metrics.csv", rows)
    metrics = read_metrics(run)
    assert metrics["success_rate/left_90"] == [0.5, 0.0]
    assert metrics["success_rate/up_45"][0] != metrics["success_rate/up_45"][0]  # nan
    out = plot_runs([run, run], tmp_path / "y.png", panels=("success_rate_by_goal",))
    assert out.read_bytes()[:8] == PNG


def test_the_recipe_plots_through_the_package(tmp_path):
    run = fake_run(tmp_path / "a")
    out = tmp_path / "figures" / "curve.png"
    subprocess.run(
        [sys.executable, "recipes/plot.py", str(run), "--out", str(out), "--panels",
         "episode_length"],
        cwd=ROOT, check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    assert out.read_bytes()[:8] == PNG


def test_metrics_csv_files_plot_under_their_labels(tmp_path):
    kept = tmp_path / "docs"
    kept.mkdir()
    for name in ("a", "b"):
        (kept / f"{name}.csv").write_bytes((fake_run(tmp_path / name) / "metrics.csv").read_bytes())
    csvs = [kept / "a.csv", kept / "b.csv"]
    assert read_metrics(csvs[0]) == read_metrics(tmp_path / "a")
    with pytest.raises(ValueError, match="Got 1 labels for 2 runs"):
        plot_runs(csvs, tmp_path / "x.png", labels=["seed 0"])
    with pytest.raises(FileNotFoundError, match="neither a training run directory"):
        plot_runs([kept / "c.csv"], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
    out = plot_runs(csvs, tmp_path / "y.png", labels=["seed 0", "seed 1"])
    assert out.read_bytes()[:8] == PNG


def test_the_recipe_names_a_label_count_that_does_not_match(tmp_path):
    runs = [str(fake_run(tmp_path / "a") / "metrics.csv"), str(fake_run(tmp_path / "b"))]
    out = tmp_path / "curve.png"
    command = [sys.executable, "recipes/plot.py", *runs, "--out", str(out), "--labels"]
    refused = subprocess.run(
        [*command, "only one"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert refused.returncode == 2 and "Got 1 labels for 2 runs" in refused.stderr
    assert not out.exists()
    subprocess.run([*command, "a", "b"], cwd=ROOT, check=True, capture_output=True, timeout=120)
    assert out.read_bytes()[:8] == PNG


def test_summary_skips_nan_success_and_names_the_files():
    rows = [
        {"iteration": 1, "env_steps": 10, "success_rate": float("nan")},
        {"iteration": 2, "env_steps": 20, "success_rate": 0.25},
        {"iteration": 3, "env_steps": 30, "success_rate": 0.0},
    ]
    text = run_summary(
        "/x/run", rows, task="cube8", wall_clock=30.0, elapsed=42.0, files={"video": "/x/v.mp4"}
    )
    assert text.splitlines()[0] == (
        "[cube8] 3 iterations, 30 env steps, 30 s: success best 0.25 (iteration 2), last 0.00"
    )
    assert "  video           /x/v.mp4" in text and "  this process    42 s in all" in text
    assert "train.py +task=cube8 resume=/x/run iterations=13" in text
    assert run_summary("/x/run", [], task="valve", wall_clock=0.0).startswith(
        "[valve] no iterations"
    )
