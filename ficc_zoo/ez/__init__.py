"""EfficientZero (Ye et al., 2021) and FICC fine-tuning: networks, targets, replay, learner, self-play.

The MCTS lives in :mod:`ficc_zoo.ez.mcts`; :func:`ficc_zoo.ez.finetune.finetune` runs a whole training.
Submodules are imported on demand so that ``import ficc_zoo.ez`` stays cheap.
"""

from __future__ import annotations

from .config import EZ_PRESETS, EZConfig

__all__ = ["EZ_PRESETS", "EZConfig"]
