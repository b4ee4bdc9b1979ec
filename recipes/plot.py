"""Learning curves from training runs: episode reward and success rate against env steps.

    python recipes/plot.py runs/valve/<run_a> runs/valve/<run_b> --out docs/valve_curve.png

Each run directory contributes one line per panel, read from its ``metrics.csv``.
"""

from __future__ import annotations

import argparse
import csv
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PANELS = (("episode_reward", "episode reward"), ("success_rate", "success rate"))


def read_metrics(run_dir: pathlib.Path) -> dict[str, list[float]]:
    """The columns of ``run_dir/metrics.csv`` as lists of floats."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no metrics.csv: is it a training run directory?")
    with open(path) as file:
        rows = list(csv.DictReader(file))
    return {key: [float(row[key]) for row in rows] for key in rows[0]} if rows else {}


def plot_runs(run_dirs: list[pathlib.Path], out: pathlib.Path, title: str | None = None) -> None:
    figure, axes = plt.subplots(1, len(PANELS), figsize=(10, 3.6))
    for run_dir in run_dirs:
        metrics = read_metrics(run_dir)
        for axis, (key, _) in zip(axes, PANELS, strict=True):
            axis.plot(metrics["env_steps"], metrics[key], marker="o", label=run_dir.name)
    for axis, (_, label) in zip(axes, PANELS, strict=True):
        axis.set_xlabel("env steps")
        axis.set_ylabel(label)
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
    args = parser.parse_args()
    plot_runs(args.runs, args.out, args.title)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
