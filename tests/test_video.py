"""mp4 writing and the README's main command (scripted rollouts of every task to video)."""

import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from pddm_torchrl.envs import TASKS
from pddm_torchrl.video import write_mp4

ROOT = Path(__file__).resolve().parents[1]


def count_frames(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    frames = 0
    while capture.read()[0]:
        frames += 1
    return frames


def test_write_mp4_round_trip(tmp_path):
    frames = torch.randint(0, 255, (6, 32, 48, 3), dtype=torch.uint8)
    path = write_mp4(frames, tmp_path / "sub" / "clip.mp4", fps=10)
    assert count_frames(path) == 6


def test_write_mp4_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        write_mp4(torch.zeros(4, 32, 48), tmp_path / "clip.mp4", fps=10)


def test_demo_writes_a_video_per_task(tmp_path):
    subprocess.run(
        [sys.executable, "recipes/demo.py", "--steps", "3", "--out", str(tmp_path)],
        cwd=ROOT,
        check=True,
    )
    for task in TASKS:
        assert 2 <= count_frames(tmp_path / f"{task}.mp4") <= 4
