"""Atomic run checkpoints: model + normalizers, optimizer, replay buffer, counters, RNG states.

A run directory holds at most one complete checkpoint, ``<run_dir>/checkpoint``:

- ``model.pt``: the ensemble's ``state_dict`` (normalizer statistics are buffers in it);
- ``buffer/``: the replay buffer, written by ``TensorDictReplayBuffer.dumps``;
- ``state.pt``: iteration counter, metrics so far, elapsed wall clock, optimizer state (if
  any) and the RNG states of ``torch``, ``numpy`` and ``random``;
- ``config.yaml``: the resolved configuration;
- ``COMPLETE``: written last; a folder without it is never read.

It is written into ``checkpoint.tmp`` and renamed into place, so a run killed at any moment
leaves either the previous complete checkpoint or the new one.
"""

from __future__ import annotations

import pathlib
import random
import shutil

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import ReplayBuffer

CHECKPOINT = "checkpoint"


def rng_states() -> dict:
    """The global RNG states of ``torch``, ``numpy`` and ``random``."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "random": random.getstate(),
    }


def restore_rng_states(states: dict) -> None:
    """Restore what :func:`rng_states` returned."""
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["random"])


def save_checkpoint(
    run_dir: str | pathlib.Path,
    *,
    model: torch.nn.Module,
    buffer: ReplayBuffer,
    state: dict,
    config: DictConfig,
) -> pathlib.Path:
    """Write a complete checkpoint of a run atomically; returns its folder."""
    run_dir = pathlib.Path(run_dir)
    final, staging, previous = (
        run_dir / name for name in (CHECKPOINT, "checkpoint.tmp", "checkpoint.old")
    )
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    torch.save(model.state_dict(), staging / "model.pt")
    buffer.dumps(staging / "buffer")
    torch.save({**state, "rng": rng_states()}, staging / "state.pt")
    (staging / "config.yaml").write_text(OmegaConf.to_yaml(config, resolve=True))
    (staging / "COMPLETE").touch()
    shutil.rmtree(previous, ignore_errors=True)
    if final.exists():
        final.rename(previous)
    staging.rename(final)
    shutil.rmtree(previous, ignore_errors=True)
    return final


def find_checkpoint(run_dir: str | pathlib.Path) -> pathlib.Path:
    """The complete checkpoint folder of ``run_dir``; a clear error if there is none.

    A run killed between the two renames of :func:`save_checkpoint` has only
    ``checkpoint.old``; it is used then.
    """
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"Run directory {run_dir} does not exist.")
    for name in (CHECKPOINT, "checkpoint.old"):
        folder = run_dir / name
        if (folder / "COMPLETE").is_file():
            return folder
    raise FileNotFoundError(
        f"No complete checkpoint in {run_dir} (expected {run_dir / CHECKPOINT}/COMPLETE)."
    )


def load_checkpoint(
    run_dir: str | pathlib.Path, *, model: torch.nn.Module, buffer: ReplayBuffer
) -> dict:
    """Load a run's checkpoint into ``model`` and ``buffer``; returns the saved state.

    The RNG states are restored too. A corrupt file raises a ``RuntimeError`` naming it; a
    model of other sizes raises the model's own shape error.
    """
    folder = find_checkpoint(run_dir)
    model_file, state_file = folder / "model.pt", folder / "state.pt"
    try:
        model_state = torch.load(model_file, weights_only=True)
        state = torch.load(state_file, weights_only=False)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise RuntimeError(f"Corrupt checkpoint in {folder}: {error}") from error
    model.load_state_dict(model_state)
    buffer.loads(folder / "buffer")
    restore_rng_states(state.pop("rng"))
    return state


def latest_run(runs_root: str | pathlib.Path, task: str) -> pathlib.Path:
    """The run of ``task`` under ``runs_root`` whose checkpoint was written last."""
    folder = pathlib.Path(runs_root) / task
    runs = {path.parent.parent for path in folder.glob("*/checkpoint*/COMPLETE")}
    if not runs:
        raise FileNotFoundError(
            f"resume=true but no run of task {task!r} with a checkpoint in {folder}."
        )
    return max(runs, key=lambda run: (find_checkpoint(run) / "COMPLETE").stat().st_mtime)
