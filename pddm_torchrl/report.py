"""What a training run leaves for its reader: learning curves from ``metrics.csv`` and the
summary that ``recipes/train.py`` prints at the end of every run.

``recipes/plot.py`` is the command-line front of :func:`plot_runs`; ``recipes/train.py`` calls
it on its own run directory when the run ends (``learning_curve.png``).
"""

from __future__ import annotations

import csv
import math
import os
import pathlib
import shlex
import sys
from collections.abc import Mapping

#: The episode metrics of the collected episodes, with their axis labels.
EPISODE_PANELS = {
    "episode_reward": "episode reward",
    "success_rate": "success rate",
    "episode_length": "episode length (steps)",
    "drop_rate": "drop rate",
    "rotation": "ball-pair rotation (deg)",
    "turn90": "turn90 success (share of episodes)",
    "turn180": "turn180 success (share of episodes)",
    "original_score": "original code's score",
    "tracking_error": "pencil tip tracking error (m)",
    "goal_reached": "goal reached at some step (share of episodes)",
}
#: Panels of a metric split by goal (``<metric>/<goal>`` columns, the cube's), one line per goal.
GOAL_PANELS = {
    f"{prefix}{key}_by_goal": f"{label}{suffix}, by goal"
    for key, label in (
        ("success_rate", "success rate"),
        ("drop_rate", "drop rate"),
        ("goal_reached", "goal reached at some step"),
    )
    for prefix, suffix in (("", ""), ("eval_", ", evaluation"))
}
#: The metrics that can be plotted, with their axis labels: the collected episodes', their
#: ``eval_`` twins (the extra evaluation episodes of ``eval_episodes=``, on the task's
#: ``eval_options``), the split by goal and the model's validation loss.
PANELS = {
    **EPISODE_PANELS,
    **{f"eval_{key}": f"{label}, evaluation" for key, label in EPISODE_PANELS.items()},
    **GOAL_PANELS,
    "validation_loss": "model validation loss",
}
#: The panels drawn unless others are asked for.
DEFAULT_PANELS = ("episode_reward", "success_rate")
#: Panels of shares of episodes, drawn on a fixed 0-1 axis.
SHARES = {
    prefix + key
    for key in ("success_rate", "drop_rate", "turn90", "turn180", "goal_reached")
    for prefix in ("", "eval_")
} | set(GOAL_PANELS)
#: The folder of the recipes the summary's commands run.
RECIPES = pathlib.Path(__file__).resolve().parents[1] / "recipes"


def metrics_path(run: str | pathlib.Path) -> pathlib.Path:
    """The metrics file of ``run``: a training run directory's ``metrics.csv``, or ``run``
    itself where it is a CSV file (a run's metrics kept elsewhere, as under ``docs/runs/``).

    Raises:
        FileNotFoundError: if ``run`` is neither a CSV file nor a folder with a ``metrics.csv``.

    Examples:
        >>> import pathlib, tempfile
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> (run / "metrics.csv").touch()
        >>> metrics_path(run) == metrics_path(run / "metrics.csv") == run / "metrics.csv"
        True
    """
    run = pathlib.Path(run)
    path = run if run.suffix == ".csv" else run / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(
            f"{run} is neither a training run directory with a metrics.csv nor a CSV file."
        )
    return path


def read_metrics(run: str | pathlib.Path) -> dict[str, list[float]]:
    """The columns of a run's metrics (:func:`metrics_path`) as lists of floats.

    Raises:
        FileNotFoundError: if ``run`` is neither a CSV file nor a folder with a ``metrics.csv``.

    Examples:
        >>> import pathlib, tempfile
        >>> from pddm_torchrl.loop import write_metrics_csv
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> write_metrics_csv(run / "metrics.csv", [{"env_steps": 10, "success_rate": 0.5}])
        >>> read_metrics(run)
        {'env_steps': [10.0], 'success_rate': [0.5]}
        >>> read_metrics(run / "metrics.csv") == read_metrics(run)
        True
    """
    with open(metrics_path(run)) as file:
        rows = list(csv.DictReader(file))
    return {key: [float(row[key]) for row in rows] for key in rows[0]} if rows else {}


def panel_lines(metrics: dict[str, list[float]], panel: str) -> dict[str, list[float]]:
    """The lines of one panel from a run's metrics, by label: the panel's column, or for a
    panel of :data:`GOAL_PANELS` every ``<metric>/<goal>`` column, labelled by goal.

    Raises:
        KeyError: where the metrics lack the panel's column(s).

    Examples:
        >>> metrics = {"success_rate": [0.5], "success_rate/left_90": [1.0],
        ...            "success_rate/right_90": [0.0]}
        >>> panel_lines(metrics, "success_rate_by_goal")
        {'left_90': [1.0], 'right_90': [0.0]}
    """
    if panel not in GOAL_PANELS:
        if panel not in metrics:
            raise KeyError(f"no column {panel!r}")
        return {"": metrics[panel]}
    prefix = panel.removesuffix("_by_goal") + "/"
    lines = {
        key.removeprefix(prefix): values
        for key, values in metrics.items()
        if key.startswith(prefix)
    }
    if not lines:
        raise KeyError(
            f"no {prefix}<goal> columns: its task has no named goals, or it was trained "
            "before they were recorded"
        )
    return lines


def plot_runs(
    runs: list[str | pathlib.Path],
    out: str | pathlib.Path,
    title: str | None = None,
    panels: tuple[str, ...] = DEFAULT_PANELS,
    labels: list[str] | None = None,
) -> pathlib.Path:
    """Draw one panel per metric against env steps, one line per run, into the image ``out``.

    Uses matplotlib's object-oriented API only (no ``pyplot``, no global backend change), so
    it runs headless and inside notebooks alike.

    Args:
        runs (list of paths): training run directories, each with a ``metrics.csv``, or
            metrics CSV files (:func:`metrics_path`).
        out (path): the image to write (PNG, or any format matplotlib infers from the suffix);
            its folder is created.
        title (str, optional): the figure's title.
        panels (tuple of str): metrics of :data:`PANELS`. Defaults to :data:`DEFAULT_PANELS`.
        labels (list of str, optional): the legend's name of each run, in the order of
            ``runs``. Defaults to each run directory's name (a CSV file's stem).

    Returns:
        pathlib.Path: ``out``.

    Raises:
        ValueError: for a panel not in :data:`PANELS`, or ``labels`` not one per run.
        KeyError: for a run whose metrics lack a panel's column.

    Examples:
        >>> import pathlib, tempfile
        >>> from pddm_torchrl.loop import write_metrics_csv
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> rows = [{"env_steps": 100 * i, "episode_reward": i, "success_rate": i / 2}
        ...         for i in range(3)]
        >>> write_metrics_csv(run / "metrics.csv", rows)
        >>> plot_runs([run], run / "curve.png").read_bytes()[:4]
        b'\\x89PNG'
    """
    from matplotlib.figure import Figure

    unknown = sorted(set(panels) - set(PANELS))
    if unknown:
        raise ValueError(f"Unknown panels {unknown}; choose from {list(PANELS)}.")
    runs = [pathlib.Path(run) for run in runs]
    if labels is None:
        labels = [run.name.removesuffix(".csv") for run in runs]
    if len(labels) != len(runs):
        raise ValueError(f"Got {len(labels)} labels for {len(runs)} runs; give one per run.")
    figure = Figure(figsize=(5 * len(panels), 3.6))
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    several = len(runs) > 1
    for run, name in zip(runs, labels, strict=True):
        metrics = read_metrics(run)
        for axis, key in zip(axes, panels, strict=True):
            try:
                lines = panel_lines(metrics, key)
            except KeyError as error:
                raise KeyError(f"{metrics_path(run)}: {error.args[0]}.") from None
            for goal, values in lines.items():
                label = ": ".join(filter(None, (name if several or not goal else "", goal)))
                axis.plot(metrics["env_steps"], values, marker="o", label=label)
    for axis, key in zip(axes, panels, strict=True):
        if key in GOAL_PANELS:
            axis.legend(fontsize=7)
        axis.set_xlabel("env steps")
        axis.set_ylabel(PANELS[key])
        axis.grid(alpha=0.3)
        if key in SHARES:
            axis.set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=7)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    return out


def evaluation_name(
    task: str,
    options: Mapping[str, object],
    planner: Mapping[str, object],
    length: int,
    episodes: int,
    seed: int,
) -> str:
    """The stem of an evaluation's or a diagnosis' files: the task, each task option, each
    planner setting changed on the command line, the episode length, the number of episodes
    and the seed, so that runs with other settings, resets or sample sizes sit beside each
    other instead of overwriting each other.

    Args:
        task (str): the task's name.
        options (mapping): the evaluation's task options (``config.evaluation_options``).
        planner (mapping): the recipe's ``planner.<key>=`` overrides.
        length (int): the episode length.
        episodes (int): the number of episodes.
        seed (int): the evaluation's seed.

    Examples:
        >>> evaluation_name("cube", {"goals": "right_90"}, {"gamma": 10}, 100, 30, 12345)
        'cube_goals-right_90_gamma-10_T100_E30_seed12345'
    """
    settings = [f"{key}-{value}" for key, value in {**options, **planner}.items()]
    return "_".join([task, *settings, f"T{length}", f"E{episodes}", f"seed{seed}"])


def duration(seconds: float) -> str:
    """A duration as a person reads it: seconds under two minutes, then minutes, then hours.

    Examples:
        >>> duration(42.4), duration(570.0), duration(7200.0)
        ('42 s', '9.5 min', '2.0 h')
    """
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def shown_path(path: str | pathlib.Path) -> str:
    """``path`` as a user would type it here: relative to the working directory when inside
    it, else absolute; quoted for a shell where needed.

    Examples:
        >>> import os
        >>> shown_path(os.path.join(os.getcwd(), "runs", "valve"))
        'runs/valve'
    """
    path = pathlib.Path(os.path.abspath(path))
    cwd = pathlib.Path.cwd()
    return shlex.quote(str(path.relative_to(cwd) if path.is_relative_to(cwd) else path))


def next_commands(
    run_dir: str | pathlib.Path, task: str, iterations: int, python: str = sys.executable
) -> dict[str, str]:
    """The command lines that evaluate, extend and plot a finished run.

    Args:
        run_dir (path): the run directory.
        task (str): the task config the run was started with (``+task=<task>``).
        iterations (int): the run's iteration count; the resume command asks for 10 more
            (a run resumed without ``iterations=`` stops at its own count).
        python (str): the interpreter. Defaults to the running one.

    Examples:
        >>> commands = next_commands("runs/valve/x", "valve", 30, python=".venv/bin/python")
        >>> commands["resume"]
        '.venv/bin/python recipes/train.py +task=valve resume=runs/valve/x iterations=40'
    """
    run, recipes, python = shown_path(run_dir), shown_path(RECIPES), shown_path(python)
    return {
        "evaluate": f"{python} {recipes}/evaluate.py run_dir={run} episodes=10",
        "resume": f"{python} {recipes}/train.py +task={task} resume={run} "
        f"iterations={iterations + 10}",
        "plot": f"{python} {recipes}/plot.py {run} --out {task}.png",
    }


def run_summary(
    run_dir: str | pathlib.Path,
    metrics: list[dict],
    *,
    task: str,
    wall_clock: float,
    elapsed: float | None = None,
    files: dict[str, str | pathlib.Path] | None = None,
    python: str = sys.executable,
) -> str:
    """The lines a training run prints when it ends.

    Best and last success rate, env steps, wall clock, the run directory, the ``files`` it
    wrote (label to path) and the commands of :func:`next_commands`.

    Args:
        run_dir (path): the run directory.
        metrics (list of dict): one row per iteration (``iteration``, ``env_steps``,
            ``success_rate``), as in ``metrics.csv``.

    Keyword Args:
        task (str): the task config the run was started with (``+task=<task>``).
        wall_clock (float): seconds of training, over every session of the run.
        elapsed (float, optional): seconds of this process, start-up to summary.
        files (dict, optional): more lines, e.g. ``{"learning curve": path}``.
        python (str): the interpreter of the commands. Defaults to the running one.

    Examples:
        >>> rows = [{"iteration": 1, "env_steps": 3400, "success_rate": 0.25},
        ...         {"iteration": 2, "env_steps": 4400, "success_rate": 0.5}]
        >>> print(run_summary("runs/valve/x", rows, task="valve", wall_clock=95.0,
        ...                   python="python"))  # doctest: +NORMALIZE_WHITESPACE
        [valve] 2 iterations, 4400 env steps, 95 s: success best 0.50 (iteration 2), last 0.50
          run directory   runs/valve/x
          evaluate        python recipes/evaluate.py run_dir=runs/valve/x episodes=10
          resume          python recipes/train.py +task=valve resume=runs/valve/x iterations=12
          plot            python recipes/plot.py runs/valve/x --out valve.png
    """
    if metrics:
        last = metrics[-1]
        finite = [row for row in metrics if not math.isnan(row["success_rate"])]
        best = max(finite, key=lambda row: row["success_rate"]) if finite else last
        headline = (
            f"[{task}] {last['iteration']} iterations, {last['env_steps']} env steps, "
            f"{duration(wall_clock)}: success best {best['success_rate']:.2f} "
            f"(iteration {best['iteration']}), last {last['success_rate']:.2f}"
        )
    else:
        headline = f"[{task}] no iterations"
    lines = {} if elapsed is None else {"this process": f"{duration(elapsed)} in all"}
    lines["run directory"] = shown_path(run_dir)
    lines.update({label: shown_path(path) for label, path in (files or {}).items()})
    iterations = metrics[-1]["iteration"] if metrics else 0
    lines.update(next_commands(run_dir, task, iterations, python))
    return "\n".join([headline, *(f"  {label:<15} {text}" for label, text in lines.items())])
