"""Checkpoint integrity: manifest checks and fallback, trimmed buffer, failed writes, run lock."""

import errno
import json
import os
import random

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from pddm_torchrl import checkpoint
from pddm_torchrl.checkpoint import (
    CorruptCheckpointError,
    find_checkpoint,
    load_checkpoint,
    lock_run,
    save_checkpoint,
)
from pddm_torchrl.loop import make_buffer
from pddm_torchrl.models import EnsembleDynamics


def transitions(count: int, start: float = 0.0) -> TensorDict:
    observation = torch.arange(start, start + count).unsqueeze(-1).expand(count, 4)
    return TensorDict(
        {"observation": observation.clone(), "next": {"reward": torch.randn(count, 1)}},
        batch_size=[count],
    )


def save(run_dir, buffer, iteration, model=None):
    return save_checkpoint(
        run_dir,
        model=model or EnsembleDynamics(4, 2, hidden_sizes=(8,)),
        buffer=buffer,
        state={"iteration": iteration},
        config=OmegaConf.create({"seed": 0}),
    )


def load(run_dir, capacity=16):
    buffer = make_buffer(capacity)
    state = load_checkpoint(run_dir, model=EnsembleDynamics(4, 2, hidden_sizes=(8,)), buffer=buffer)
    return state, buffer


def test_a_wrapped_buffer_resumes_with_the_same_rows_and_write_position(tmp_path):
    buffer = make_buffer(16)
    buffer.extend(transitions(20))  # wraps: rows 0-3 hold transitions 16-19
    save(tmp_path, buffer, 1)
    _, restored = load(tmp_path)
    assert len(restored) == 16
    assert restored.writer.state_dict() == buffer.writer.state_dict()
    torch.testing.assert_close(restored.storage[:16], buffer.storage[:16])
    more = transitions(3, start=100.0)
    buffer.extend(more.clone())
    restored.extend(more.clone())
    torch.testing.assert_close(restored.storage[:16], buffer.storage[:16])


def test_an_empty_buffer_round_trips(tmp_path):
    save(tmp_path, make_buffer(16), 1)
    state, restored = load(tmp_path)
    assert state["iteration"] == 1 and len(restored) == 0


def test_rng_states_round_trip_through_a_weights_only_checkpoint(tmp_path):
    save(tmp_path, make_buffer(16), 1)
    expected = (torch.rand(3), np.random.rand(3), random.random())
    load(tmp_path)
    torch.testing.assert_close(torch.rand(3), expected[0])
    np.testing.assert_array_equal(np.random.rand(3), expected[1])
    assert random.random() == expected[2]


def test_only_the_filled_rows_are_written(tmp_path):
    buffer = make_buffer(200_000)
    buffer.extend(transitions(30))
    folder = save(tmp_path, buffer, 1)
    size = sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())
    assert size < 5_000_000, f"a 30-transition checkpoint takes {size} bytes"
    _, restored = load(tmp_path, capacity=200_000)
    torch.testing.assert_close(restored.storage[:30], buffer.storage[:30])


def truncate(path):
    path.write_bytes(path.read_bytes()[:-10])


def overwrite_with_random_bytes(path):
    path.write_bytes(os.urandom(path.stat().st_size))


DAMAGES = [
    ("buffer.pt", truncate, "size"),
    ("buffer.pt", os.remove, "missing"),
    ("model.pt", overwrite_with_random_bytes, "checksum"),
    ("state.pt", overwrite_with_random_bytes, "checksum"),
    ("config.yaml", lambda path: path.write_text(""), "size"),
    ("MANIFEST.json", lambda path: path.write_text(""), "unreadable"),
    ("MANIFEST.json", os.remove, "missing"),
]


@pytest.mark.parametrize(("name", "damage", "problem"), DAMAGES)
def test_a_damaged_checkpoint_names_the_file_and_the_problem(tmp_path, name, damage, problem):
    buffer = make_buffer(16)
    buffer.extend(transitions(5))
    folder = save(tmp_path, buffer, 1)
    damage(folder / name)
    with pytest.raises(CorruptCheckpointError, match=f"corrupt checkpoint: .*{name}: {problem}"):
        load(tmp_path)
    with pytest.raises(CorruptCheckpointError, match=name):
        find_checkpoint(tmp_path)


@pytest.mark.parametrize(("name", "damage", "problem"), DAMAGES)
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, name, damage, problem):
    buffer = make_buffer(16)
    buffer.extend(transitions(5))
    save(tmp_path, buffer, 1)
    buffer.extend(transitions(5, start=5.0))
    folder = save(tmp_path, buffer, 2)
    damage(folder / name)
    with pytest.warns(UserWarning, match=f"{name}: {problem}.*using the previous checkpoint"):
        state, restored = load(tmp_path)
    assert state["iteration"] == 1 and len(restored) == 5
    with pytest.warns(UserWarning, match=name):
        assert find_checkpoint(tmp_path).name == "checkpoint.prev"


@pytest.mark.parametrize("name", ["model.pt", "state.pt", "buffer.pt"])
def test_unreadable_bytes_behind_a_matching_manifest_are_never_unpickled(tmp_path, name):
    folder = save(tmp_path, make_buffer(16), 1)
    payload = os.urandom(64)
    (folder / name).write_bytes(payload)
    manifest = json.loads((folder / "MANIFEST.json").read_text())
    manifest[name] = {"size": 64, "sha256": checkpoint.hashlib.sha256(payload).hexdigest()}
    (folder / "MANIFEST.json").write_text(json.dumps(manifest))
    with pytest.raises(
        CorruptCheckpointError, match=f"{name}: not a readable weights-only"
    ) as info:
        load(tmp_path)
    assert "weights_only" not in str(info.value).replace("weights-only", "")


@pytest.mark.parametrize("failing_file", [0, 2, 5])
def test_a_failed_write_names_the_folder_and_keeps_the_last_checkpoint(
    tmp_path, monkeypatch, failing_file
):
    buffer = make_buffer(16)
    buffer.extend(transitions(5))
    save(tmp_path, buffer, 1)
    written = []
    real_write = checkpoint._write

    def full_disk(path, data):
        if len(written) == failing_file:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written.append(path)
        real_write(path, data)

    monkeypatch.setattr(checkpoint, "_write", full_disk)
    with pytest.raises(OSError, match=r"checkpoint\.tmp .*No space left.*needs \d+ bytes") as info:
        save(tmp_path, buffer, 2)
    assert info.value.errno == errno.ENOSPC
    assert not (tmp_path / "checkpoint.tmp").exists()
    monkeypatch.undo()
    state, _ = load(tmp_path)
    assert state["iteration"] == 1


def test_a_second_lock_on_a_run_names_the_holder(tmp_path):
    held = lock_run(tmp_path)
    with pytest.raises(RuntimeError, match=f"in use by another process \\(pid {os.getpid()}"):
        lock_run(tmp_path)
    held.close()
    lock_run(tmp_path).close()
