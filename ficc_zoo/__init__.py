"""ficc-zoo: FICC world models pretrained from action-free videos, and the tools around them."""

from __future__ import annotations

__version__ = "0.1.0"

from .adapter import ActionAdapter
from .config import FICCConfig, ObsConfig
from .envs import make_env
from .errors import FICCError
from .model import FICCLoss, FICCModel, LatentAction
from .registry import list_models, load

__all__ = [
    "ActionAdapter",
    "FICCConfig",
    "FICCError",
    "FICCLoss",
    "FICCModel",
    "LatentAction",
    "ObsConfig",
    "__version__",
    "list_models",
    "load",
    "make_env",
]


def _extend_path_for_source_checkout() -> None:
    # Installed, `cli/` and `checkpoints/` live inside this package (pyproject's package-dir). In a
    # source checkout they sit beside it, so `import ficc_zoo.cli` from the repo root would fail without
    # this; the check on pyproject.toml keeps it from ever applying to an installed copy.
    from pathlib import Path

    here = Path(__file__).resolve().parent
    root = here.parent
    in_checkout = (root / "cli" / "main.py").is_file() and (root / "pyproject.toml").is_file()
    if in_checkout and not (here / "cli").exists():
        __path__.append(str(root))


_extend_path_for_source_checkout()
