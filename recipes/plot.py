"""Learning curves from training runs: episode reward, success rate and episode length
against env steps.

    python recipes/plot.py runs/valve/<run_a> runs/valve/<run_b> --out docs/valve_curve.png
    python recipes/plot.py runs/baoding/<run> --panels episode_reward episode_length drop_rate
    python recipes/plot.py runs/baoding/<run> docs/runs/baoding_seed1.csv --labels mine "seed 1"

Each run, a run directory or a metrics CSV kept elsewhere, contributes one line per panel,
named by ``--labels`` or else by the directory's name or the file's stem
(:func:`pddm_torchrl.report.plot_runs`, which every training run also calls on itself when it
ends: ``<run_dir>/learning_curve.png``).
"""

from __future__ import annotations

import argparse
import pathlib

from pddm_torchrl.report import DEFAULT_PANELS, PANELS, plot_runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=pathlib.Path, help="run directories or CSVs")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("learning_curve.png"))
    parser.add_argument("--title")
    parser.add_argument("--panels", nargs="+", default=list(DEFAULT_PANELS), choices=list(PANELS))
    parser.add_argument("--labels", nargs="+", help="the legend's name of each run, in order")
    args = parser.parse_args()
    try:
        plot_runs(args.runs, args.out, args.title, tuple(args.panels), args.labels)
    except (FileNotFoundError, KeyError, ValueError) as error:
        parser.error(error.args[0])  # checked before the image is written
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
