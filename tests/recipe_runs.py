"""Helpers of the tests that run ``recipes/train.py`` in a subprocess and read its run
directory (``test_train.py``, ``test_ray.py``, ``test_diagnose.py``)."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def train(*overrides: str, **kwargs):
    """Run ``recipes/train.py`` with ``overrides`` to its end (:func:`run_recipe`)."""
    return run_recipe("train.py", *overrides, **kwargs)


def evaluate(*overrides: str, **kwargs):
    """Run ``recipes/evaluate.py`` with ``overrides`` to its end (:func:`run_recipe`)."""
    return run_recipe("evaluate.py", *overrides, **kwargs)


def run_recipe(
    script: str, *overrides: str, env: dict | None = None, check: bool = True, timeout: float = 600
):
    """Run ``recipes/<script>`` with ``overrides`` to its end; with ``check``, a failure shows
    the end of its stderr."""
    result = subprocess.run(
        [sys.executable, f"recipes/{script}", *overrides],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check:
        assert result.returncode == 0, result.stderr[-3000:]
    return result


def read_metrics(run_dir: Path) -> list[dict]:
    """The rows of ``run_dir/metrics.csv``, as strings."""
    with open(run_dir / "metrics.csv") as file:
        return list(csv.DictReader(file))


def train_then_sigkill(
    *overrides: str, runs: Path, iterations: int, env: dict | None = None, timeout: float = 300
) -> Path:
    """Start a 50-iteration ``recipes/train.py`` run, SIGKILL it once its ``metrics.csv``
    (the only one under ``runs``) lists ``iterations`` rows, and return its run directory."""
    process = subprocess.Popen(
        [sys.executable, "recipes/train.py", *overrides, "iterations=50"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + timeout
    run_dir = None
    while time.monotonic() < deadline and process.poll() is None:
        found = list(runs.glob("*/metrics.csv"))
        if found and len(read_metrics(found[0].parent)) >= iterations:
            run_dir = found[0].parent
            break
        time.sleep(0.2)
    if process.poll() is None:
        os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert run_dir is not None, f"the run wrote no {iterations} iterations in {timeout} s"
    return run_dir
