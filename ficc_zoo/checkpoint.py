"""The checkpoint format: a directory following huggingface_hub's ModelHubMixin layout.

    config.json         {"model_type": "ficc", "ficc_zoo_version": ..., "config": FICCConfig fields}
    model.safetensors   every parameter and buffer (BN statistics included)
    adapter.json        optional: a fitted ActionAdapter (counting table + mapping)
    metrics.json        optional: results of ``ficc evaluate`` / training
    README.md           optional: the model card

We do not use ``PyTorchModelHubMixin`` itself: its writes are not atomic, it cannot check files
against pinned sha256 digests, and its config round trip does not rebuild nested dataclasses. The
files it would write are the same, so Hub tooling reads these directories as usual. Nothing here
unpickles: tensors come from safetensors, everything else is JSON.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .config import FICCConfig
from .errors import CheckpointError, FICCError
from .io import atomic_dir

if TYPE_CHECKING:
    from .model import FICCModel

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
ADAPTER_NAME = "adapter.json"
METRICS_NAME = "metrics.json"
CARD_NAME = "README.md"
MODEL_TYPE = "ficc"


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(
    model: FICCModel,
    directory: str | Path,
    *,
    adapter: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    card: str | None = None,
    extra_files: dict[str, str] | None = None,
) -> Path:
    """Write a checkpoint directory atomically (temp dir + rename); returns its path."""
    from safetensors.torch import save_file

    from . import __version__

    directory = Path(directory)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    with atomic_dir(directory) as tmp:
        config = {"model_type": MODEL_TYPE, "ficc_zoo_version": __version__, "config": model.config.to_dict()}
        (tmp / CONFIG_NAME).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "model_type": MODEL_TYPE})
        if adapter is not None:
            (tmp / ADAPTER_NAME).write_text(json.dumps(adapter, indent=2) + "\n")
        if metrics is not None:
            (tmp / METRICS_NAME).write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
        if card is not None:
            (tmp / CARD_NAME).write_text(card)
        for name, text in (extra_files or {}).items():
            (tmp / name).write_text(text)
    return directory


def read_config(directory: str | Path) -> FICCConfig:
    """Read and validate ``config.json`` of a checkpoint directory."""
    directory = Path(directory)
    path = directory / CONFIG_NAME
    if not directory.is_dir():
        raise CheckpointError(
            f"{directory} is not a checkpoint directory; pass a folder holding {CONFIG_NAME}"
        )
    if not path.is_file():
        raise CheckpointError(
            f"{directory} has no {CONFIG_NAME}; it is not a FICC checkpoint (or is incomplete)"
        )
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"{path} is not valid JSON ({e.__class__.__name__}); re-download the checkpoint"
        ) from None
    if (
        not isinstance(raw, dict)
        or raw.get("model_type") != MODEL_TYPE
        or not isinstance(raw.get("config"), dict)
    ):
        raise CheckpointError(
            f"{path} is not a FICC config (model_type != 'ficc'); point to a ficc-zoo checkpoint"
        )
    try:
        return FICCConfig.from_dict(raw["config"])
    except FICCError as e:
        raise CheckpointError(f"{path}: {e}") from None


def verify_files(directory: str | Path, expected: dict[str, str]) -> None:
    """Check every listed file's sha256 before anything reads it; refuse on a mismatch."""
    directory = Path(directory)
    for name, digest in expected.items():
        path = directory / name
        if not path.is_file():
            raise CheckpointError(f"{path} is missing; re-download the checkpoint (e.g. `ficc pull`)")
        actual = sha256_file(path)
        if actual != digest:
            raise CheckpointError(
                f"{path} has sha256 {actual[:12]}... but {digest[:12]}... was expected: the file was modified "
                "or corrupted; delete it and pull the model again"
            )


def load_state(directory: str | Path) -> dict[str, torch.Tensor]:
    """Read ``model.safetensors`` (safetensors never executes code, unlike pickle)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(directory) / WEIGHTS_NAME
    if not path.is_file():
        raise CheckpointError(
            f"{Path(directory)} has no {WEIGHTS_NAME}; the checkpoint is incomplete, re-download it"
        )
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        first = str(e).splitlines()[0] if str(e) else e.__class__.__name__
        raise CheckpointError(
            f"{path} is not a valid safetensors file ({first}); it may be truncated or a pickle in disguise, "
            "re-download it"
        ) from None


def load_checkpoint(
    directory: str | Path,
    device: str | torch.device = "cpu",
    expected_sha256: dict[str, str] | None = None,
) -> FICCModel:
    """Build a :class:`FICCModel` from a checkpoint directory, checking config against tensors."""
    from .model import FICCModel

    directory = Path(directory)
    if expected_sha256:
        verify_files(directory, expected_sha256)
    config = read_config(directory)
    model = FICCModel(config)
    state = load_state(directory)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        detail = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise CheckpointError(
            f"{directory / WEIGHTS_NAME} does not match its {CONFIG_NAME} ({detail}); the files come from "
            "different models, re-save or re-download the checkpoint"
        )
    for name, tensor in state.items():
        if tuple(tensor.shape) != tuple(own[name].shape):
            raise CheckpointError(
                f"{directory / WEIGHTS_NAME}: tensor {name} has shape {tuple(tensor.shape)} but the config "
                f"implies {tuple(own[name].shape)}; the config and weights do not belong together"
            )
    model.load_state_dict(state)
    model.eval()
    return model.to(device)


def read_json_file(directory: str | Path, name: str) -> dict[str, Any] | None:
    """An optional JSON file of a checkpoint (adapter.json, metrics.json), or None if absent."""
    path = Path(directory) / name
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise CheckpointError(f"{path} is not valid JSON; delete it or re-download the checkpoint") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} must hold a JSON object; delete it or re-download the checkpoint")
    return data
