"""Episode videos through OpenCV (CSVLogger's mp4 path needs torchcodec, absent here)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["write_episode_video"]


def write_episode_video(
    path: str | Path,
    frames: Sequence[np.ndarray],
    *,
    instruction: str = "",
    success: bool | None = None,
    scale: int = 4,
    fps: int = 20,
) -> Path:
    """Writes ``frames`` (each ``[h, w, 3]`` uint8 RGB) to an mp4 at ``path`` atomically,
    upscaled ``scale`` times (nearest), with the instruction and the outcome on every frame."""
    import cv2

    if not frames:
        raise ValueError("an episode video needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    banner = 28
    size = (w * scale, h * scale + banner)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        os.unlink(tmp)
        raise RuntimeError(f"OpenCV cannot write mp4 video to {path}")
    outcome = {None: "", True: "SUCCESS", False: "failure"}[success]
    colour = (0, 160, 0) if success else (0, 0, 200)
    try:
        for k, frame in enumerate(frames):
            big = cv2.resize(
                np.ascontiguousarray(frame[..., ::-1]),
                (w * scale, h * scale),
                interpolation=cv2.INTER_NEAREST,
            )
            canvas = np.full((size[1], size[0], 3), 255, np.uint8)
            canvas[banner:] = big
            cv2.putText(
                canvas,
                instruction[: 12 * w * scale // 100],
                (4, 18),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
            if k == len(frames) - 1 and outcome:
                cv2.putText(
                    canvas,
                    outcome,
                    (8, banner + 20),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.6,
                    colour,
                    2,
                    cv2.LINE_AA,
                )
            writer.write(canvas)
    finally:
        writer.release()
    # OpenCV reports no write error (a full disk leaves a truncated file): read it back
    capture = cv2.VideoCapture(tmp)
    written = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else 0
    capture.release()
    if written != len(frames):
        os.unlink(tmp)
        raise OSError(
            f"writing {path} failed: {written} of {len(frames)} frames readable back (is the "
            "disk full?); no video was written"
        )
    os.replace(tmp, path)
    return path
