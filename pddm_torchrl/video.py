"""Writing rendered frames (TorchRL's ``"pixels"`` entries) to mp4 files with OpenCV."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import torch


def write_mp4(
    frames: torch.Tensor | np.ndarray, path: str | pathlib.Path, fps: float
) -> pathlib.Path:
    """Write RGB frames to an mp4 file (``mp4v`` codec).

    Args:
        frames (Tensor or ndarray): uint8, shape ``[T, H, W, 3]`` (RGB, as rendered by MuJoCo).
        path (str or Path): the output file; its folder is created if needed.
        fps (float): frames per second (``1 / control_timestep`` plays in real time).

    Returns:
        Path: the written file.

    Examples:
        >>> import tempfile, torch
        >>> frames = torch.zeros(4, 32, 48, 3, dtype=torch.uint8)
        >>> write_mp4(frames, tempfile.mkdtemp() + "/clip.mp4", fps=10).suffix
        '.mp4'
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"Expected uint8 frames of shape [T, H, W, 3], got {frames.dtype} {frames.shape}."
        )
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise OSError(f"OpenCV could not open {path} for writing.")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
