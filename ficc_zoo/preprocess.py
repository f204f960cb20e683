"""Turn one raw frame (any size, RGB or gray) into the model's frame: crop, grayscale, INTER_AREA resize.

This is the single place where pixels are converted, so that recorded, ingested and live (wrapper)
frames all go through exactly the same operations. Grayscale happens before the resize, as in
gymnasium's ``AtariPreprocessing`` and SB3's ``WarpFrame``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import ObsConfig
from .errors import DataError

#: (left, top, width, height) in source pixels, OpenCV's rectangle convention.
Crop = tuple[int, int, int, int]


def parse_crop(text: str) -> Crop:
    """Parse ``X,Y,W,H`` (the CLI's ``--crop``) into a crop box."""
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4 or values[0] < 0 or values[1] < 0 or values[2] < 1 or values[3] < 1:
        raise DataError(f"crop {text!r} is not X,Y,W,H with X,Y >= 0 and W,H >= 1; e.g. --crop 0,34,160,160")
    return (values[0], values[1], values[2], values[3])


def as_hwc(frame: np.ndarray, what: str = "frame") -> np.ndarray:
    """View a uint8 frame as (H, W, C) with C in {1, 3}; refuse anything else with a one-line error."""
    if frame.dtype != np.uint8:
        raise DataError(f"{what} has dtype {frame.dtype}; expected uint8 (convert with .astype(np.uint8))")
    if frame.ndim == 2:
        return frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] not in (1, 3):
        raise DataError(
            f"{what} has shape {tuple(frame.shape)}; expected (H, W), (H, W, 1) or (H, W, 3) "
            "(drop an alpha channel with frame[..., :3])"
        )
    return frame


def preprocess_frame(frame: np.ndarray, obs: ObsConfig, crop: Crop | None = None) -> np.ndarray:
    """One RGB (or gray) uint8 frame -> ``(obs.height, obs.width, obs.frame_channels)`` uint8.

    ``crop`` is (left, top, width, height) in source pixels and is applied first. A gray source is
    replicated to three channels when ``obs`` is RGB.
    """
    img = as_hwc(frame)
    if crop is not None:
        x, y, w, h = crop
        if x + w > img.shape[1] or y + h > img.shape[0]:
            raise DataError(
                f"crop {x},{y},{w},{h} does not fit a {img.shape[1]}x{img.shape[0]} frame; "
                "choose a box inside the frame"
            )
        img = img[y : y + h, x : x + w]
    if obs.grayscale:
        gray = (
            cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY) if img.shape[2] == 3 else img[:, :, 0]
        )
        out = _resize(gray, obs)
        return out[:, :, None]
    rgb = img if img.shape[2] == 3 else np.repeat(img, 3, axis=2)
    return _resize(rgb, obs)


def _resize(img: np.ndarray, obs: ObsConfig) -> np.ndarray:
    if img.shape[0] == obs.height and img.shape[1] == obs.width:
        return np.ascontiguousarray(img)
    # INTER_AREA: the interpolation EfficientZero and the Atari wrappers use when shrinking frames.
    return cv2.resize(np.ascontiguousarray(img), (obs.width, obs.height), interpolation=cv2.INTER_AREA)
