"""Action-free video data: record (``collect``), convert once (``ingest``), store and sample windows.

>>> store = open_dataset("my_videos/", FICCConfig.preset("tiny").obs)
>>> sampler = WindowSampler([store], window=9, batch_size=32, seed=0)
>>> frames = sampler.batch(step)  # uint8 (32, 9, C, H, W), the same for the same (seed, step)
"""

from __future__ import annotations

from .collect import collect
from .sampler import WindowSampler
from .sources import SourceOptions, detect_source
from .store import FrameStore, check_compatible, ingest, open_dataset

__all__ = [
    "FrameStore",
    "SourceOptions",
    "WindowSampler",
    "check_compatible",
    "collect",
    "detect_source",
    "ingest",
    "open_dataset",
]
