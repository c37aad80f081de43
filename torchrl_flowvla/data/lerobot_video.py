"""Camera frames in mp4 files, as LeRobot stores them: encoded and decoded with PyAV.

``encode_video`` writes uint8 ``[T, H, W, 3]`` frames at ``fps`` (frame ``i`` at ``i / fps``;
LeRobot's defaults: AV1 through SVT-AV1, ``yuv420p``, crf 30, a keyframe every 2 frames).
``decode_frames`` returns the frames at given timestamps, seeking to the first one, and
raises :class:`~torchrl_flowvla.io.DatasetError` for a codec PyAV cannot decode (naming
it), a missing or unreadable file and a timestamp the video does not hold.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

from torchrl_flowvla.io import DatasetError

__all__ = ["encode_video", "decode_frames", "video_codec", "DEFAULT_CODEC"]

#: LeRobot's encoder settings (lerobot.datasets.video_utils.encode_video_frames)
DEFAULT_CODEC = {"codec": "libsvtav1", "pix_fmt": "yuv420p", "crf": 30, "g": 2}


def _av():
    try:
        import av
    except ImportError as err:  # pragma: no cover - an optional dependency
        raise ImportError("video datasets need PyAV: pip install -e '.[lerobot]'") from err
    return av


def encode_video(
    frames: np.ndarray,
    path: str | Path,
    fps: int,
    *,
    codec: str = DEFAULT_CODEC["codec"],
    pix_fmt: str = DEFAULT_CODEC["pix_fmt"],
    crf: int | None = DEFAULT_CODEC["crf"],
    g: int | None = DEFAULT_CODEC["g"],
) -> Path:
    """Writes ``frames`` (uint8 ``[T, H, W, 3]``, RGB) to ``path``; frame ``i`` gets
    timestamp ``i / fps``. Written beside ``path`` and renamed into place."""
    av = _av()
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or not len(frames):
        raise ValueError(
            f"frames must be uint8 [T, H, W, 3], T >= 1; got {frames.dtype} {frames.shape}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.mp4")
    options = {}
    if crf is not None:
        options["crf"] = str(crf)
    if g is not None:
        options["g"] = str(g)
    with av.open(str(tmp), mode="w") as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = pix_fmt
        stream.time_base = Fraction(1, fps)
        for i, frame in enumerate(frames):
            out = av.VideoFrame.from_ndarray(frame, format="rgb24")
            out.pts = i
            for packet in stream.encode(out):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
    return path


def video_codec(path: str | Path) -> str:
    """The codec name of the first video stream of ``path``."""
    av = _av()
    try:
        with av.open(str(path)) as container:
            return container.streams.video[0].codec_context.name
    except (av.error.FFmpegError, IndexError) as err:
        raise DatasetError(f"cannot read the video {path}: {err}") from err


def decode_frames(
    path: str | Path, timestamps: Sequence[float], *, tolerance_s: float = 1e-3
) -> np.ndarray:
    """The frames of ``path`` at ``timestamps`` (seconds, increasing), uint8
    ``[len(timestamps), H, W, 3]``. Seeks to the keyframe before the first timestamp and
    decodes forward; each timestamp must match a frame within ``tolerance_s``."""
    av = _av()
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"the video {path} is missing")
    wanted = [float(t) for t in timestamps]
    if not wanted:
        return np.zeros((0, 0, 0, 3), dtype=np.uint8)
    if any(b < a for a, b in zip(wanted, wanted[1:], strict=False)):
        raise ValueError("timestamps must be increasing")
    try:
        container = av.open(str(path))
    except av.error.FFmpegError as err:
        raise DatasetError(f"cannot open the video {path}: {err}") from err
    with container:
        if not container.streams.video:
            raise DatasetError(f"{path} holds no video stream")
        stream = container.streams.video[0]
        name = stream.codec_context.name
        try:
            av.codec.Codec(name, "r")
        except Exception as err:  # noqa: BLE001 - PyAV raises UnknownCodecError and others
            raise DatasetError(
                f"{path} is encoded with {name!r}, which this PyAV build cannot decode "
                f"(decoders: libdav1d for AV1, h264); re-encode it or install a PyAV with it"
            ) from err
        base = stream.time_base
        out, k = [], 0
        try:
            container.seek(max(0, int(wanted[0] / base)), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * base)
                if k < len(wanted) and wanted[k] < t - tolerance_s:
                    raise DatasetError(
                        f"{path} has no frame at t={wanted[k]:.4f} s (next frame at {t:.4f} s)"
                    )
                if k < len(wanted) and abs(t - wanted[k]) <= tolerance_s:
                    out.append(frame.to_ndarray(format="rgb24"))
                    k += 1
                if k == len(wanted):
                    break
        except av.error.FFmpegError as err:
            raise DatasetError(f"cannot decode the video {path}: {err}") from err
    if k < len(wanted):
        raise DatasetError(
            f"{path} ends before t={wanted[k]:.4f} s ({k} of {len(wanted)} frames found): "
            "the timestamp is outside the video, or the file is truncated"
        )
    return np.stack(out)
