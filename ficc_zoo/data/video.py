"""Read any video OpenCV can decode, and write lossless ones.

Recorded episodes are FFV1 in Matroska (``.mkv``): lossless, so the frames a user trains on are
bit-identical to the ones the emulator produced (tests check the round trip), and it is one of the
codecs the FFmpeg inside ``opencv-python-headless`` can encode.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError

# The FFmpeg inside OpenCV prints its own diagnostics ("moov atom not found", "File ended prematurely")
# straight to stderr, beside the one-line DataError that says the same with the fix. Set
# OPENCV_FFMPEG_LOGLEVEL yourself (e.g. 24 for warnings) to see them again.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".webm", ".gif", ".mov", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")
LOSSLESS_SUFFIX = ".mkv"
LOSSLESS_FOURCC = "FFV1"


def video_info(path: str | os.PathLike[str]) -> tuple[int, float]:
    """(frame count as the container reports it, or -1; frames per second, or 0) without decoding."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise DataError(
                f"cannot open video {path}: not a video OpenCV can decode, or the file is damaged"
            )
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    return (count if count > 0 else -1), fps


def read_video(path: str | os.PathLike[str], allow_truncated: bool = False) -> Iterator[np.ndarray]:
    """Yield the RGB uint8 frames of a video; a damaged, empty or truncated file is a DataError."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise DataError(f"cannot open video {path}: not a video OpenCV can decode, or the file is damaged")
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            n += 1
            yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else frame
    finally:
        cap.release()
    if n == 0:
        raise DataError(f"video {path} has no frames: the file is empty or unreadable; re-export it")
    # Containers whose count is estimated from the duration can be off by a frame or two.
    if reported > 0 and n < reported - max(1, reported // 50) and not allow_truncated:
        raise DataError(
            f"video {path} is truncated: decoded {n} of {reported} frames; re-download or re-encode it, "
            "or pass --allow-truncated to keep the frames that decode"
        )


class LosslessVideoWriter:
    """Append RGB (or gray) uint8 frames to a lossless FFV1 ``.mkv``, one at a time (constant memory).

    OpenCV's writer fails silently (a full disk included), so :meth:`close` reopens the file and checks
    its frame count: a short file is a DataError, never a silently shorter episode.
    """

    def __init__(self, path: str | os.PathLike[str], fps: float) -> None:
        self.path = Path(path)
        self.fps = fps
        self.count = 0
        self._writer: cv2.VideoWriter | None = None

    def write(self, frame: np.ndarray) -> None:
        if self._writer is None:
            h, w = frame.shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*LOSSLESS_FOURCC)
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise DataError(
                    f"cannot write video {self.path}: OpenCV has no FFV1 encoder or the folder is "
                    "not writable"
                )
        rgb = (
            frame
            if frame.ndim == 3 and frame.shape[2] == 3
            else np.repeat(frame.reshape(*frame.shape[:2], 1), 3, 2)
        )
        self._writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))
        self.count += 1

    def abort(self) -> None:
        """Release the file without verifying it (the caller is failing anyway)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def close(self) -> int:
        """Finish the file and verify it; returns the number of frames written."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self.count == 0:
            raise DataError(f"no frames to write to {self.path}")
        found, _ = video_info(self.path)
        if found != self.count:
            raise DataError(
                f"writing {self.path} failed after {max(found, 0)} of {self.count} frames (disk full?); "
                "free space and retry"
            )
        return self.count


def write_video(path: str | os.PathLike[str], frames: Iterable[np.ndarray], fps: float) -> int:
    """Write frames as a lossless FFV1 ``.mkv`` and verify it; returns the number written."""
    writer = LosslessVideoWriter(path, fps)
    try:
        for frame in frames:
            writer.write(frame)
    except BaseException:
        writer.abort()
        raise
    return writer.close()
