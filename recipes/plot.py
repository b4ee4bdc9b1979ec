"""Learning curves from training runs: episode reward, success rate and episode length
against env steps.

    python recipes/plot.py runs/valve/<run_a> runs/valve/<run_b> --out docs/valve_curve.png
    python recipes/plot.py runs/baoding/<run> --panels episode_reward episode_length drop_rate

Each run directory contributes one line per panel, read from its ``metrics.csv``.
"""

from __future__ import annotations

import argparse
import csv
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: The metrics that can be plotted, with their axis labels.
PANELS = {
    "episode_reward": "episode reward",
    "success_rate": "success rate",
    "episode_length": "episode length (steps)",
    "drop_rate": "drop rate",
    "validation_loss": "model validation loss",
    "rotation": "ball-pair rotation (deg)",
    "turn90": "turn90 success (share of episodes)",
    "turn180": "turn180 success (share of episodes)",
    "original_score": "original code's score",
}
#: The panels drawn unless others are asked for.
DEFAULT_PANELS = ("episode_reward", "success_rate")


def read_metrics(run_dir: pathlib.Path) -> dict[str, list[float]]:
    """The columns of ``run_dir/metrics.csv`` as lists of floats."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no metrics.csv: is it a training run directory?")
    with open(path) as file:
        rows = list(csv.DictReader(file))
    return {key: [float(row[key]) for row in rows] for key in rows[0]} if rows else {}


def plot_runs(
    run_dirs: list[pathlib.Path],
    out: pathlib.Path,
    title: str | None = None,
    panels: tuple[str, ...] = DEFAULT_PANELS,
) -> None:
    unknown = sorted(set(panels) - set(PANELS))
    if unknown:
        raise ValueError(f"Unknown panels {unknown}; choose from {list(PANELS)}.")
    figure, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    axes = axes[0]
    for run_dir in run_dirs:
        metrics = read_metrics(run_dir)
        missing = [key for key in panels if key not in metrics]
        if missing:
            raise KeyError(f"{run_dir}/metrics.csv has no column {missing}.")
        for axis, key in zip(axes, panels, strict=True):
            axis.plot(metrics["env_steps"], metrics[key], marker="o", label=run_dir.name)
    for axis, key in zip(axes, panels, strict=True):
        axis.set_xlabel("env steps")
        axis.set_ylabel(PANELS[key])
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=pathlib.Path)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("learning_curve.png"))
    parser.add_argument("--title")
    parser.add_argument("--panels", nargs="+", default=list(DEFAULT_PANELS), choices=list(PANELS))
    args = parser.parse_args()
    plot_runs(args.runs, args.out, args.title, tuple(args.panels))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
