"""Verified, atomic run checkpoints: model + normalizers, optimizer, replay buffer, counters, RNGs.

A run directory holds its newest complete checkpoint, ``<run_dir>/checkpoint``, and the one
before it, ``<run_dir>/checkpoint.prev``:

- ``model.pt``: the ensemble's ``state_dict`` (normalizer statistics are buffers in it);
- ``buffer.pt``: the filled rows of the replay buffer and its writer's position (not the
  whole capacity);
- ``state.pt``: iteration counter, metrics so far, elapsed wall clock, optimizer state (if
  any) and the RNG states of ``torch``, ``numpy`` and ``random``;
- ``config.yaml``: the resolved configuration;
- ``MANIFEST.json``: the size and sha256 of each file above;
- ``COMPLETE``: written last; a folder without it is never read.

Every file is serialized in memory, then written into ``checkpoint.tmp``, which is renamed into
place, so a run killed at any moment leaves a complete checkpoint. A checkpoint is verified
against its manifest before it is read and every ``torch.load`` is ``weights_only``: a damaged
checkpoint raises :class:`CorruptCheckpointError`, or the previous checkpoint is used with a
warning.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import pathlib
import random
import shutil
import warnings
from collections.abc import Callable
from typing import IO, TypeVar

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

CHECKPOINT, PREVIOUS, STAGING = "checkpoint", "checkpoint.prev", "checkpoint.tmp"
MANIFEST, COMPLETE, LOCK = "MANIFEST.json", "COMPLETE", ".lock"
Read = TypeVar("Read")


class CorruptCheckpointError(RuntimeError):
    """A checkpoint file is missing, of the wrong size or checksum, or unreadable."""

    def __init__(self, path: pathlib.Path, problem: str):
        super().__init__(f"corrupt checkpoint: {path}: {problem}")


def rng_states() -> dict:
    """The global RNG states of ``torch``, ``numpy`` and ``random``, as ``weights_only`` types."""
    numpy_state = np.random.get_state(legacy=False)
    key = numpy_state["state"]["key"]
    numpy_state["state"]["key"] = torch.from_numpy(key.astype(np.int64))
    return {"torch": torch.get_rng_state(), "numpy": numpy_state, "random": random.getstate()}


def restore_rng_states(states: dict) -> None:
    """Restore what :func:`rng_states` returned."""
    torch.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    numpy_state["state"]["key"] = numpy_state["state"]["key"].numpy().astype(np.uint32)
    np.random.set_state(numpy_state)
    random.setstate(states["random"])


def _serialize(value) -> bytes:
    """``torch.save`` of ``value`` into memory, so its size is known before anything is written."""
    stream = io.BytesIO()
    torch.save(value, stream)
    return stream.getvalue()


def buffer_state(buffer: ReplayBuffer) -> dict:
    """The filled rows of ``buffer`` (in storage order) and its writer's state.

    The rows are copied, so that saving them writes ``len(buffer)`` rows, not the capacity.
    """
    filled = len(buffer.storage)
    rows = buffer.storage[:filled].clone().to_dict() if filled else None
    return {"rows": rows, "len": filled, "writer": buffer.writer.state_dict()}


def restore_buffer(buffer: ReplayBuffer, state: dict) -> None:
    """Empty ``buffer`` and refill it from :func:`buffer_state`: same rows, length and cursor."""
    capacity = buffer.storage.max_size
    if state["len"] > capacity:
        raise ValueError(
            f"the checkpoint holds {state['len']} transitions, more than the buffer's "
            f"capacity {capacity} (buffer_size)."
        )
    buffer.empty()
    if state["len"]:
        buffer.extend(TensorDict(state["rows"], batch_size=[state["len"]]))
    buffer.writer.load_state_dict(state["writer"])


def _write(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` into ``path`` and flush it to disk (the one writer of a checkpoint)."""
    with open(path, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())


def save_checkpoint(
    run_dir: str | pathlib.Path,
    *,
    model: torch.nn.Module,
    buffer: ReplayBuffer,
    state: dict,
    config: DictConfig,
) -> pathlib.Path:
    """Write a complete checkpoint of a run atomically; returns its folder.

    The checkpoint it replaces becomes ``checkpoint.prev``. A failed write (a full disk, any
    ``OSError``) removes ``checkpoint.tmp``, keeps the complete checkpoints as they were and
    raises an ``OSError`` naming the folder, the bytes needed and the bytes free.
    """
    run_dir = pathlib.Path(run_dir)
    final, previous, staging = (run_dir / name for name in (CHECKPOINT, PREVIOUS, STAGING))
    files = {
        "model.pt": _serialize(model.state_dict()),
        "buffer.pt": _serialize(buffer_state(buffer)),
        "state.pt": _serialize({**state, "rng": rng_states()}),
        "config.yaml": OmegaConf.to_yaml(config, resolve=True).encode(),
    }
    manifest = {
        name: {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        for name, data in files.items()
    }
    files[MANIFEST] = json.dumps(manifest, indent=1).encode()
    files[COMPLETE] = b""
    shutil.rmtree(staging, ignore_errors=True)
    try:
        staging.mkdir(parents=True)
        for name, data in files.items():
            _write(staging / name, data)
    except OSError as error:
        shutil.rmtree(staging, ignore_errors=True)
        needed = sum(len(data) for data in files.values())
        free = shutil.disk_usage(run_dir).free if run_dir.is_dir() else 0
        raise OSError(
            error.errno or errno.EIO,
            f"could not write the checkpoint into {staging} ({error.strerror or error}): it "
            f"needs {needed} bytes, {free} bytes are free there; the last complete checkpoint "
            f"of {run_dir} is kept",
        ) from error
    shutil.rmtree(previous, ignore_errors=True)
    if final.exists():
        final.rename(previous)
    staging.rename(final)
    return final


def verify_checkpoint(folder: pathlib.Path) -> None:
    """Check every file of ``folder`` against its manifest; a :class:`CorruptCheckpointError`."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        raise CorruptCheckpointError(folder / MANIFEST, "missing") from None
    except (OSError, ValueError) as error:
        raise CorruptCheckpointError(folder / MANIFEST, f"unreadable ({error})") from None
    if not isinstance(manifest, dict):
        raise CorruptCheckpointError(folder / MANIFEST, "not a mapping of file names")
    for name, expected in manifest.items():
        path = folder / name
        if not path.is_file():
            raise CorruptCheckpointError(path, "missing")
        size = path.stat().st_size
        if size != expected["size"]:
            raise CorruptCheckpointError(path, f"size {size} bytes, expected {expected['size']}")
        if hashlib.sha256(path.read_bytes()).hexdigest() != expected["sha256"]:
            raise CorruptCheckpointError(path, "checksum mismatch (sha256)")


def load_weights(path: pathlib.Path):
    """``torch.load(path, weights_only=True)``; a :class:`CorruptCheckpointError` if it fails.

    Nothing is ever unpickled beyond ``weights_only`` types, whatever the file holds.
    """
    try:
        return torch.load(path, weights_only=True)
    except Exception as error:  # noqa: BLE001 - any load failure means a damaged file
        # torch's own message would suggest weights_only=False: never for a damaged file.
        problem = f"not a readable weights-only torch file ({type(error).__name__})"
        raise CorruptCheckpointError(path, problem) from None


def _first_readable(
    run_dir: str | pathlib.Path, read: Callable[[pathlib.Path], Read]
) -> tuple[pathlib.Path, Read]:
    """``(folder, read(folder))`` of the newest complete checkpoint ``read`` accepts.

    ``read`` raises :class:`CorruptCheckpointError` on a damaged checkpoint; the previous one is
    tried then, with a warning. Raises the last such error when no checkpoint is readable, a
    ``FileNotFoundError`` when there is none.
    """
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"Run directory {run_dir} does not exist.")
    folders = [run_dir / name for name in (CHECKPOINT, PREVIOUS)]
    complete = [folder for folder in folders if (folder / COMPLETE).is_file()]
    if not complete:
        raise FileNotFoundError(
            f"No complete checkpoint in {run_dir} (expected {run_dir / CHECKPOINT}/{COMPLETE})."
        )
    for folder, fallback in zip(complete, complete[1:], strict=False):
        try:
            return folder, read(folder)
        except CorruptCheckpointError as error:
            warnings.warn(f"{error}; using the previous checkpoint {fallback}", stacklevel=3)
    return complete[-1], read(complete[-1])


def find_checkpoint(run_dir: str | pathlib.Path) -> pathlib.Path:
    """The newest complete checkpoint folder of ``run_dir`` that matches its manifest.

    A damaged ``checkpoint`` falls back to ``checkpoint.prev`` with a warning (also the folder
    left by a run killed between the two renames of :func:`save_checkpoint`).
    """
    return _first_readable(run_dir, verify_checkpoint)[0]


def _read_checkpoint(folder: pathlib.Path) -> tuple[dict, dict, dict]:
    """The verified model, buffer and state of ``folder``, read before any is applied."""
    verify_checkpoint(folder)
    return tuple(load_weights(folder / name) for name in ("model.pt", "buffer.pt", "state.pt"))


def load_checkpoint(
    run_dir: str | pathlib.Path, *, model: torch.nn.Module, buffer: ReplayBuffer
) -> dict:
    """Load a run's checkpoint into ``model`` and ``buffer``; returns the saved state.

    The RNG states are restored too. Every file is verified and read before anything is
    loaded: a damaged checkpoint falls back to the previous one (a warning) or raises
    :class:`CorruptCheckpointError` naming the file. A model of other sizes raises the model's
    own shape error.
    """
    _, (model_state, saved_buffer, state) = _first_readable(run_dir, _read_checkpoint)
    model.load_state_dict(model_state)
    restore_buffer(buffer, saved_buffer)
    restore_rng_states(state.pop("rng"))
    return state


def latest_run(runs_root: str | pathlib.Path, task: str) -> pathlib.Path:
    """The run in ``runs_root/<task>`` (``task``: a ``+task=`` choice) whose checkpoint was
    written last."""
    folder = pathlib.Path(runs_root) / task
    completes = list(folder.glob(f"*/checkpoint*/{COMPLETE}"))
    if not completes:
        raise FileNotFoundError(
            f"resume=true but no run of +task={task} with a checkpoint in {folder}."
        )
    return max(completes, key=lambda path: path.stat().st_mtime).parent.parent


def lock_run(run_dir: pathlib.Path) -> IO:
    """Hold ``<run_dir>/.lock`` for as long as the returned file stays open (the process).

    A second process on the same run gets a ``RuntimeError`` naming the holder's pid.
    """
    lock = open(run_dir / LOCK, "a+")  # noqa: SIM115 - held open for the process lifetime
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip() or "unknown"
        lock.close()
        raise RuntimeError(
            f"run directory {run_dir} is in use by another process (pid {holder} holds "
            f"{run_dir / LOCK}); wait for it to end or stop it before resuming this run."
        ) from None
    lock.truncate(0)
    lock.write(str(os.getpid()))
    lock.flush()
    return lock
