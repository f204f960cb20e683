"""FICC pretraining: the optimisation recipe (:class:`PretrainConfig`) and the :class:`Trainer` loop.

A run directory holds everything a run writes::

    RUN_DIR/run.json                  what was trained on what (checked by --resume)
    RUN_DIR/metrics.jsonl             one JSON record per log interval and per validation
    RUN_DIR/tb/                       TensorBoard events (when tensorboard is installed)
    RUN_DIR/checkpoints/step-NNNNNNNN FICC checkpoint + trainer_state.{json,safetensors} (last N kept)
    RUN_DIR/best/                     FICC checkpoint with the lowest held-out loss so far
    RUN_DIR/final/                    FICC checkpoint at the last step: the model users load

Resuming is exact: the sampler and the augmentation are pure functions of (seed, step, rank), the
learning rate a pure function of the step, and the checkpoint stores weights, BN statistics, momentum
buffers and the torch RNG. Nothing is pickled: tensors go through safetensors, the rest is JSON.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import dataclasses
import errno
import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from .augment import AugmentConfig, Augmenter
from .checkpoint import load_state, save_checkpoint
from .config import FICCConfig, parse_override, parse_value
from .errors import CheckpointError, ConfigError, DataError
from .io import atomic_dir, atomic_write_json, remove_stale_temps
from .logging_utils import MetricsLogger
from .model import FICCLoss, FICCModel, count_parameters
from .signals import StopRequest

if TYPE_CHECKING:
    from collections.abc import Callable

RUN_NAME = "run.json"
RUN_KIND = "ficc-pretrain-run"
RUN_FORMAT = 1
STATE_JSON = "trainer_state.json"
STATE_TENSORS = "trainer_state.safetensors"
LOSS_TERMS = ("total", "consistency", "obs", "diff", "vq", "state_l1", "perplexity")

TrainPreset = Literal["paper", "large", "tiny", "released"]


@dataclass(frozen=True)
class PretrainConfig:
    """How to optimise a FICC model; ``preset`` gives the named recipes.

    Fields in :attr:`RUNTIME_FIELDS` only affect speed or bookkeeping and may change on ``--resume``;
    every other field must match the run being resumed.
    """

    steps: int = 50_000
    #: Global batch (windows per step, summed over DDP ranks).
    batch_size: int = 256
    #: ``cosine``: lr -> final_lr over ``steps`` (Table 8). ``released``: the authors' code, 1k-step stages
    #: with a geometric warm-up from ``warmup_start_lr`` and a geometric decay, momentum reset every stage.
    schedule: Literal["cosine", "released"] = "cosine"
    #: ``sgd`` (Table 8 and the released code) or ``adam`` (the ``tiny`` CPU recipe: a few thousand steps
    #: with sum-over-pixel losses of very different scales, where per-parameter step sizes learn faster).
    optimizer: Literal["sgd", "adam"] = "sgd"
    lr: float = 0.02
    final_lr: float = 2e-4
    momentum: float = 0.9
    weight_decay: float = 1e-4
    #: Max gradient norm (Table 8: 10); 0 disables clipping.
    grad_clip: float = 10.0
    #: Clip each top-level module (R, D, LAG, decoders, ...) separately, as the released code does.
    clip_per_module: bool = False
    stage_steps: int = 1000
    warmup_stages: int = 4
    total_stages: int = 50
    warmup_start_lr: float = 1e-5
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    seed: int = 0
    #: Fraction of every dataset's episodes held out for the validation loss.
    val_fraction: float = 0.05
    val_batches: int = 4
    # -- runtime: speed and bookkeeping ---------------------------------------------------------------
    checkpoint_every: int = 1000
    keep_last: int = 3
    log_every: int = 10
    #: torch threads on CPU; 0 = the cores this process may use (divided among local DDP ranks).
    threads: int = 0
    #: DataLoader workers; -1 = 0 on CPU (the batch gather is cheap), 4 on CUDA.
    num_workers: int = -1
    #: bf16 autocast: ``auto`` = on for CUDA only.
    amp: Literal["auto", "on", "off"] = "auto"
    #: channels_last memory format: ``auto`` = on for CUDA and CPU (measured faster on both).
    channels_last: Literal["auto", "on", "off"] = "auto"
    compile: bool = False
    #: On Linux CPU runs, stop glibc from returning and re-mapping large buffers every step (page faults).
    tune_malloc: bool = True
    progress: bool = True

    RUNTIME_FIELDS = (
        "checkpoint_every",
        "keep_last",
        "log_every",
        "threads",
        "num_workers",
        "amp",
        "channels_last",
        "compile",
        "tune_malloc",
        "progress",
        "val_batches",
    )

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "stage_steps", "total_stages", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name}={getattr(self, name)} must be >= 1")
        for name in ("lr", "final_lr", "warmup_start_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"train.{name}={getattr(self, name)} must be > 0")
        if self.optimizer not in ("sgd", "adam"):
            raise ConfigError(f"train.optimizer={self.optimizer!r}; use 'sgd' or 'adam'")
        if self.schedule not in ("cosine", "released"):
            raise ConfigError(f"train.schedule={self.schedule!r}; use 'cosine' or 'released'")
        if not 0 <= self.warmup_stages < self.total_stages:
            raise ConfigError("train.warmup_stages must be >= 0 and < train.total_stages")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"train.val_fraction={self.val_fraction} must be in (0, 1)")
        if self.keep_last < 1 or self.val_batches < 0 or self.grad_clip < 0:
            raise ConfigError("train.keep_last must be >= 1, train.val_batches and train.grad_clip >= 0")
        for name, allowed in (("amp", ("auto", "on", "off")), ("channels_last", ("auto", "on", "off"))):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"train.{name}={getattr(self, name)!r}; use one of {', '.join(allowed)}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> PretrainConfig:
        """``paper`` / ``large``: Table 8. ``released``: the authors' code. ``tiny``: minutes on a CPU."""
        base: dict[str, Any]
        if name in ("paper", "large"):
            base = {}
        elif name == "released":
            base = {
                "schedule": "released",
                "weight_decay": 0.01,
                "batch_size": 128,
                "clip_per_module": True,
            }
        elif name == "tiny":
            base = {
                "steps": 3000,
                "batch_size": 64,
                "checkpoint_every": 500,
                "val_batches": 2,
                "optimizer": "adam",
                "lr": 2e-3,
                "final_lr": 2e-4,
                "weight_decay": 0.0,
                "augment": AugmentConfig(per_window=True),
            }
        else:
            raise ConfigError(f"unknown preset {name!r}; choose one of paper, large, tiny, released")
        base.update(overrides)
        return cls.from_dict(base)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PretrainConfig:
        data = dict(data)
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown train field(s) {sorted('train.' + u for u in unknown)}")
        aug = data.get("augment")
        if isinstance(aug, dict):
            try:
                data["augment"] = AugmentConfig(**aug)
            except TypeError as e:
                raise ConfigError(f"invalid train.augment: {e}") from None
        return cls(**data)

    def recipe(self) -> dict[str, Any]:
        """The fields that determine the optimisation (what --resume must find unchanged)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.RUNTIME_FIELDS}


def parse_train_override(text: str) -> tuple[str, Any]:
    """Parse ``train.key=value`` (``train.lr=0.01``, ``train.augment.pad=0``) into a typed pair."""
    key, _, raw = text.partition("=")
    key = key.strip().removeprefix("train.")
    default_cfg = PretrainConfig()
    if key.startswith("augment."):
        sub = key.removeprefix("augment.")
        if sub not in {f.name for f in fields(AugmentConfig)}:
            raise ConfigError(f"unknown train field 'train.{key}'; see `ficc pretrain --help`")
        default = getattr(default_cfg.augment, sub)
    elif key in {f.name for f in fields(PretrainConfig)} and key != "augment":
        default = getattr(default_cfg, key)
    else:
        raise ConfigError(f"unknown train field 'train.{key}'; see `ficc pretrain --help`")
    try:
        value = parse_value(raw, default)
    except ValueError:
        raise ConfigError(
            f"train.{key}={raw!r} has the wrong type; expected {type(default).__name__}"
        ) from None
    return key, value


def apply_config_overrides(
    model_config: FICCConfig, train_config: PretrainConfig, overrides: Sequence[str]
) -> tuple[FICCConfig, PretrainConfig]:
    """Apply CLI ``--set`` strings: ``train.*`` to the recipe, the rest (``obs.*`` too) to the model."""
    from .config import apply_overrides

    model_sets: list[str] = []
    train: dict[str, Any] = train_config.to_dict()
    for text in overrides:
        if "=" not in text:
            raise ConfigError(f"override {text!r} is not key=value; e.g. --set num_codes=16 or train.lr=0.01")
        if text.strip().startswith("train."):
            key, value = parse_train_override(text)
            if key.startswith("augment."):
                train["augment"] = {**train["augment"], key.removeprefix("augment."): value}
            else:
                train[key] = value
        else:
            parse_override(text)  # validates the key early with its own message
            model_sets.append(text)
    return apply_overrides(model_config, model_sets), PretrainConfig.from_dict(train)


# -- learning rate ----------------------------------------------------------------------------------


def learning_rate(config: PretrainConfig, step: int) -> float:
    """The learning rate of (0-based) ``step``: a pure function, so resuming needs only the step."""
    if config.schedule == "cosine":
        progress = min(step / max(config.steps - 1, 1), 1.0)
        return config.final_lr + 0.5 * (config.lr - config.final_lr) * (1.0 + math.cos(math.pi * progress))
    stage = min(step // config.stage_steps, config.total_stages - 1)
    if stage < config.warmup_stages:
        return config.warmup_start_lr * (config.lr / config.warmup_start_lr) ** (stage / config.warmup_stages)
    decay_stages = config.total_stages - config.warmup_stages
    return config.lr * (config.final_lr / config.lr) ** ((stage - config.warmup_stages) / decay_stages)


def _resets_momentum(config: PretrainConfig, step: int) -> bool:
    """The released code re-creates its optimiser at the start of every stage."""
    return config.schedule == "released" and step > 0 and step % config.stage_steps == 0


# -- process set-up ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group torchrun describes in the environment (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    info = DistInfo(
        rank=int(os.environ["RANK"]),
        world_size=world,
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        local_world_size=int(os.environ.get("LOCAL_WORLD_SIZE", "1")),
    )
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info


def cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def tune_glibc_malloc() -> bool:
    """Keep freed activation buffers in the heap instead of unmapping them (Linux/glibc only).

    Without this, glibc hands every large buffer back to the kernel and re-maps it next step; on the
    reference machine a third of the released code's CPU time was those page faults.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


def _ignore_sigint(worker_id: int) -> None:
    """Ctrl-C reaches the whole process group; workers leave it to the trainer, which saves first."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _derived_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


# -- the loss module DDP wraps ----------------------------------------------------------------------


class _Objective(nn.Module):
    """``forward`` = FICCModel.loss, so DDP / torch.compile see the whole objective as one call."""

    def __init__(self, model: FICCModel):
        super().__init__()
        self.model = model

    def forward(self, frames: Tensor, augment: Callable[[Tensor, int], Tensor] | None = None) -> FICCLoss:
        return self.model.loss(frames, augment=augment)


def unused_parameters(model: FICCModel) -> list[str]:
    """Parameters the objective never reaches (e.g. coarse decoder heads of a single-scale loss).

    Found with one tiny forward/backward on a copy, so the real model's BN statistics are untouched.
    They are frozen before training: DDP requires every trainable parameter to get a gradient.
    """
    probe = copy.deepcopy(model).train()
    cfg = model.config
    o = cfg.obs
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(
        0, 256, (2, cfg.unroll_steps + o.frame_stack, o.frame_channels, o.height, o.width), generator=gen
    ).to(torch.uint8)
    device = next(probe.parameters()).device
    probe.loss(frames.to(device)).total.backward()
    return [name for name, p in probe.named_parameters() if p.requires_grad and p.grad is None]


# -- trainer state ----------------------------------------------------------------------------------


def _save_trainer_state(
    directory: Path, model: FICCModel, optimizer: torch.optim.Optimizer, meta: dict[str, Any]
) -> None:
    from safetensors.torch import save_file

    names = {id(p): n for n, p in model.named_parameters()}
    tensors: dict[str, Tensor] = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            # SGD keeps momentum_buffer; Adam keeps step, exp_avg and exp_avg_sq.
            for key, value in optimizer.state.get(p, {}).items():
                if isinstance(value, Tensor):
                    tensors[f"optim/{key}/{names[id(p)]}"] = value.detach().to("cpu").contiguous()
    tensors["rng/torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng/cuda"] = torch.cuda.get_rng_state()
    save_file(tensors, str(directory / STATE_TENSORS), metadata={"format": "ficc-trainer-state"})
    (directory / STATE_JSON).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def _load_trainer_state(directory: Path) -> tuple[dict[str, Any], dict[str, Tensor]]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        meta = json.loads((directory / STATE_JSON).read_text())
        tensors = load_file(str(directory / STATE_TENSORS))
    except (OSError, json.JSONDecodeError, SafetensorError, ValueError) as e:
        raise CheckpointError(
            f"{directory} has an unreadable trainer state ({e.__class__.__name__}); delete that checkpoint "
            "folder and --resume again from the previous one"
        ) from None
    return meta, tensors


def _checkpoint_dirs(run_dir: Path) -> list[tuple[int, Path]]:
    root = run_dir / "checkpoints"
    found = []
    if root.is_dir():
        for d in root.iterdir():
            if d.name.startswith("step-") and (d / STATE_JSON).is_file():
                with contextlib.suppress(ValueError):
                    found.append((int(d.name.removeprefix("step-")), d))
    return sorted(found)


# -- the trainer ------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    step: int
    interrupted: bool
    final: Path | None
    best_val: float | None
    last: dict[str, float]


class Learner:
    """The model, its optimiser and one optimisation step: what a Trainer (or a benchmark) runs.

    Sets up the process for speed first: torch threads = cores (CPU), the glibc heap setting, bf16
    autocast and channels_last where configured, frozen unused parameters, DDP under torchrun.
    """

    def __init__(
        self,
        model_config: FICCConfig,
        config: PretrainConfig,
        device: str | torch.device = "cpu",
        dist: DistInfo | None = None,
    ):
        self.model_config = model_config
        self.config = config
        self.device = torch.device(device)
        self.dist = dist or DistInfo()
        if self.device.type == "cpu":
            threads = config.threads or max(1, cpu_cores() // self.dist.local_world_size)
            torch.set_num_threads(threads)
            if config.tune_malloc:
                tune_glibc_malloc()
        torch.manual_seed(config.seed)
        self.model = FICCModel(model_config).to(self.device)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.frozen = sorted(unused_parameters(self.model))
        frozen = set(self.frozen)
        for name, p in self.model.named_parameters():
            if name in frozen:
                p.requires_grad_(False)
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer: torch.optim.Optimizer
        if config.optimizer == "adam":
            self.optimizer = torch.optim.Adam(
                trainable, lr=learning_rate(config, 0), weight_decay=config.weight_decay
            )
        else:
            self.optimizer = torch.optim.SGD(
                trainable,
                lr=learning_rate(config, 0),
                momentum=config.momentum,
                weight_decay=config.weight_decay,
            )
        objective: nn.Module = _Objective(self.model)
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            objective = DDP(objective, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        if config.compile:
            objective = torch.compile(objective)  # type: ignore[assignment]
        self.objective = objective
        self.augmenter = Augmenter(config.augment) if config.augment.enabled else None

    @property
    def channels_last(self) -> bool:
        return self.config.channels_last != "off"

    @property
    def amp(self) -> bool:
        return self.config.amp == "on" or (self.config.amp == "auto" and self.device.type == "cuda")

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        if not self.amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def _clip(self) -> None:
        if self.config.grad_clip <= 0:
            return
        groups = list(self.model.children()) if self.config.clip_per_module else [self.model]
        for module in groups:
            params = [p for p in module.parameters() if p.grad is not None]
            if params:
                torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip)

    def train_step(self, step: int, frames: Tensor) -> Tensor:
        """Optimisation step ``step`` (0-based) on uint8 windows; returns the detached LOSS_TERMS."""
        lr = learning_rate(self.config, step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        if _resets_momentum(self.config, step):
            self.optimizer.state.clear()
        if self.augmenter is not None:
            self.augmenter.reseed(_derived_seed(self.config.seed, step, self.dist.rank, 3))
        self.model.train()
        with self.autocast():
            loss: FICCLoss = self.objective(frames, self.augmenter)
        self.optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        self._clip()
        self.optimizer.step()
        return torch.stack([getattr(loss, n).detach().float() for n in LOSS_TERMS])


class Trainer:
    """Pretrains a :class:`FICCModel` on one or more frame stores (several = one multi-game model).

    ``stores`` are ``ficc_zoo.data.FrameStore`` objects (``open_dataset``); every store is sampled with
    equal weight, so each game contributes the same number of windows whatever its size. Under
    ``torchrun`` each process trains on its share of the global batch through DDP.
    """

    def __init__(
        self,
        model_config: FICCConfig,
        config: PretrainConfig,
        stores: Sequence[Any],
        run_dir: str | Path,
        *,
        device: str | torch.device = "cpu",
        resume: bool = False,
        sources: Sequence[str] | None = None,
    ):
        from .data import WindowSampler

        if not stores:
            raise DataError("no training data given; pass at least one dataset (store dir, video, .npy)")
        self.model_config = model_config
        self.config = config
        self.stores = list(stores)
        self.run_dir = Path(run_dir)
        self.device = torch.device(device)
        self.dist = init_distributed(self.device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", self.dist.local_rank)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        for store in self.stores:
            if tuple(store.obs.frame_shape) != model_config.obs.frame_shape:
                raise DataError(
                    f"dataset {store.path} has frames {tuple(store.obs.frame_shape)} but the model expects "
                    f"{model_config.obs.frame_shape}; re-open it with the model's obs settings"
                )
        if config.batch_size % self.dist.world_size:
            raise ConfigError(
                f"batch size {config.batch_size} is not divisible by the {self.dist.world_size} DDP processes"
            )
        self.local_batch = config.batch_size // self.dist.world_size
        self.window = model_config.unroll_steps + model_config.obs.frame_stack
        self.sources = [str(s) for s in (sources or [store.path for store in self.stores])]
        self.run_info = {
            "kind": RUN_KIND,
            "format": RUN_FORMAT,
            "model_config": model_config.to_dict(),
            "train_recipe": config.recipe(),
            "world_size": self.dist.world_size,
            "data": [self._describe(s) for s in self.stores],
        }
        self.start_step = 0
        self.best_val: float | None = None
        resume_from = self._check_run_dir(resume)
        self.learner = Learner(model_config, config, self.device, self.dist)
        self.model = self.learner.model
        self.optimizer = self.learner.optimizer
        if resume_from is not None:
            self._restore(resume_from)

        weights = [1.0] * len(self.stores)
        rank_seed = _derived_seed(config.seed, self.dist.rank, 1)
        self.sampler = WindowSampler(
            self.stores,
            self.window,
            batch_size=self.local_batch,
            seed=rank_seed,
            weights=weights,
            split="train",
            val_fraction=config.val_fraction,
        )
        self.val_sampler = None
        if config.val_batches > 0 and self.dist.is_main:
            try:
                self.val_sampler = WindowSampler(
                    self.stores,
                    self.window,
                    batch_size=min(self.local_batch, 64),
                    seed=_derived_seed(config.seed, 2),
                    weights=weights,
                    split="val",
                    val_fraction=config.val_fraction,
                )
            except DataError as e:
                print(f"warning: no validation split ({e}); best/ follows the training loss", file=sys.stderr)

    # -- set-up helpers ---------------------------------------------------------------------------
    @staticmethod
    def _describe(store: Any) -> dict[str, Any]:
        return {
            "name": Path(str(store.path)).name,
            "num_frames": int(store.num_frames),
            "episodes": len(store.episodes),
        }

    def _check_run_dir(self, resume: bool) -> Path | None:
        run_file = self.run_dir / RUN_NAME
        if not resume:
            # Rank 0 alone checks and claims the directory; the others would see its run.json.
            if not self.dist.is_main:
                return None
            if run_file.exists() or _checkpoint_dirs(self.run_dir):
                raise ConfigError(
                    f"{self.run_dir} already holds a pretraining run; pass --resume to continue it or choose "
                    "another --out"
                )
            atomic_write_json(run_file, {**self.run_info, "sources": self.sources})
            return None
        if not run_file.is_file():
            raise ConfigError(
                f"{self.run_dir} is not a ficc pretrain run (no {RUN_NAME}); drop --resume to start a new "
                "run there"
            )
        try:
            saved = json.loads(run_file.read_text())
        except (OSError, json.JSONDecodeError):
            raise ConfigError(f"{run_file} is unreadable; it is not a ficc pretrain run directory") from None
        if not isinstance(saved, dict) or saved.get("kind") != RUN_KIND:
            raise ConfigError(
                f"{run_file} was not written by ficc pretrain; point --out at a pretraining run"
            )
        for key, what in (
            ("model_config", "model config"),
            ("train_recipe", "training recipe"),
            ("world_size", "number of DDP processes"),
            ("data", "training data"),
        ):
            if saved.get(key) != json.loads(json.dumps(self.run_info[key])):
                diff = _first_difference(saved.get(key), self.run_info[key])
                raise ConfigError(
                    f"cannot resume {self.run_dir}: the {what} differs from the saved run ({diff}); use the "
                    "same preset, --set values and data, or start a new run with another --out"
                )
        if self.dist.is_main:
            # A kill during a checkpoint write leaves hidden temp copies; nothing else writes here now.
            for folder in (self.run_dir, self.run_dir / "checkpoints"):
                remove_stale_temps(folder)
        found = _checkpoint_dirs(self.run_dir)
        if not found:
            if self.dist.is_main:
                print(f"note: {self.run_dir} has no checkpoint yet; starting from step 0", file=sys.stderr)
            return None
        return found[-1][1]

    def _restore(self, directory: Path) -> None:
        meta, tensors = _load_trainer_state(directory)
        state = load_state(directory)
        try:
            self.model.load_state_dict(state)
        except RuntimeError:
            raise CheckpointError(
                f"{directory} does not match this model; the run directory was modified, start a new run"
            ) from None
        params = dict(self.model.named_parameters())
        for key, tensor in tensors.items():
            if key.startswith("optim/"):
                _, slot, name = key.split("/", 2)
                p = params[name]
                # Adam's step counter stays a float32 scalar; moment buffers follow the parameter.
                dtype = tensor.dtype if slot == "step" else p.dtype
                self.optimizer.state[p][slot] = tensor.to(
                    device=p.device if slot != "step" else "cpu", dtype=dtype
                )
        torch.set_rng_state(tensors["rng/torch"])
        if "rng/cuda" in tensors and self.device.type == "cuda":
            torch.cuda.set_rng_state(tensors["rng/cuda"])
        self.start_step = int(meta["step"])
        best = meta.get("best_val")
        self.best_val = float(best) if best is not None else None

    # -- the loop ---------------------------------------------------------------------------------
    def _batches(self, start: int, stop: int) -> Iterator[Tensor]:
        from torch.utils.data import DataLoader

        workers = self.config.num_workers
        if workers < 0:
            workers = 4 if self.device.type == "cuda" else 0
        dataset = self.sampler.as_dataset(start, stop - start)
        loader = DataLoader(
            dataset,
            batch_size=None,
            num_workers=workers,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
            prefetch_factor=4 if workers > 0 else None,
            worker_init_fn=_ignore_sigint if workers > 0 else None,
        )
        for batch in loader:
            frames = torch.as_tensor(batch)
            yield frames.to(self.device, non_blocking=True)

    @torch.no_grad()
    def validate(self) -> dict[str, float] | None:
        """Mean loss terms over the fixed held-out windows (eval-mode BN, no augmentation)."""
        sampler = self.val_sampler
        if sampler is None:
            return None
        self.model.eval()
        total = torch.zeros(len(LOSS_TERMS), dtype=torch.float64)
        for i in range(self.config.val_batches):
            frames = torch.as_tensor(sampler.batch(i)).to(self.device)
            with self.learner.autocast():
                loss = self.model.loss(frames)
            total += torch.stack([getattr(loss, n).detach().double().cpu() for n in LOSS_TERMS])
        self.model.train()
        mean = (total / self.config.val_batches).tolist()
        return {f"val/{n}": v for n, v in zip(LOSS_TERMS, mean)}

    def save(self, step: int, val: dict[str, float] | None, last: dict[str, float]) -> Path:
        """Write checkpoints/step-N atomically (model + trainer state), update best/, prune old ones."""
        directory = self.run_dir / "checkpoints" / f"step-{step:08d}"
        metrics = {"step": step, **last, **(val or {})}
        score = val["val/total"] if val else last.get("train/total")
        improved = (
            score is not None and math.isfinite(score) and (self.best_val is None or score < self.best_val)
        )
        if improved:
            self.best_val = score
        try:
            with atomic_dir(directory) as tmp:
                save_checkpoint(self.model, tmp, metrics=metrics)
                meta = {
                    "step": step,
                    "best_val": self.best_val,
                    "seed": self.config.seed,
                    "world_size": self.dist.world_size,
                    "saved_at": time.time(),
                }
                _save_trainer_state(tmp, self.model, self.optimizer, meta)
            if improved:
                save_checkpoint(self.model, self.run_dir / "best", metrics=metrics)
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            # atomic_dir has removed the partial copy; the previous checkpoints are untouched.
            kept = _checkpoint_dirs(self.run_dir)
            kept_text = f"the last complete checkpoint is {kept[-1][1]}" if kept else "no checkpoint was kept"
            raise CheckpointError(
                f"disk full while writing the checkpoint at step {step} in {self.run_dir}; {kept_text}: free "
                "space, then run the same command with --resume"
            ) from None
        for _, old in _checkpoint_dirs(self.run_dir)[: -self.config.keep_last]:
            shutil.rmtree(old, ignore_errors=True)
        return directory

    def fit(self, until: int | None = None) -> TrainResult:
        """Train from the current step to ``config.steps`` (or stop, checkpointed, at step ``until``).

        SIGINT / SIGTERM finish the current step, save a checkpoint and return ``interrupted=True``;
        a second SIGINT aborts at once.
        """
        cfg = self.config
        stop = min(cfg.steps, until) if until is not None else cfg.steps
        main = self.dist.is_main
        logger = MetricsLogger(self.run_dir, self.start_step, tensorboard=main) if main else None
        if main and self.start_step == 0 and logger is not None:
            logger.log(
                0,
                {
                    "event": "start",
                    "parameters": count_parameters(self.model),
                    "frozen_unused": len(self.learner.frozen),
                    "world_size": self.dist.world_size,
                    "threads": torch.get_num_threads(),
                    "datasets": len(self.stores),
                },
            )
        stop_request = StopRequest().install()
        progress = None
        if main and cfg.progress:
            from tqdm.auto import tqdm

            progress = tqdm(
                total=cfg.steps, initial=self.start_step, desc="pretrain", unit="step", dynamic_ncols=True
            )
        step = self.start_step
        last: dict[str, float] = {}
        saved_at = step
        interrupted = False
        acc = torch.zeros(len(LOSS_TERMS), device=self.device)
        acc_n = 0
        tick = time.perf_counter()
        try:
            for frames in self._batches(step, stop):
                acc += self.learner.train_step(step, frames)
                acc_n += 1
                step += 1
                if progress is not None:
                    progress.update(1)
                if step % cfg.log_every == 0 or step == stop:
                    elapsed = time.perf_counter() - tick
                    values = (acc / acc_n).tolist()
                    last = {f"train/{n}": v for n, v in zip(LOSS_TERMS, values)}
                    last["lr"] = learning_rate(cfg, step - 1)
                    last["samples_per_s"] = acc_n * cfg.batch_size / max(elapsed, 1e-9)
                    if logger is not None:
                        logger.log(step, last)
                    if progress is not None:
                        progress.set_postfix(
                            loss=f"{values[0]:.3f}",
                            cons=f"{values[1]:.3f}",
                            obs=f"{values[2]:.1f}",
                            diff=f"{values[3]:.1f}",
                            vq=f"{values[4]:.3f}",
                            ppl=f"{values[6]:.1f}",
                            refresh=False,
                        )
                    acc.zero_()
                    acc_n = 0
                    tick = time.perf_counter()
                if self._should_stop(stop_request.signal):
                    interrupted = True
                    break
                if step % cfg.checkpoint_every == 0 and step < stop:
                    self._checkpoint(step, last, logger)
                    saved_at = step
            if step > saved_at:
                self._checkpoint(step, last, logger)
            final = None
            if main and step >= cfg.steps and not interrupted:
                final = self.run_dir / "final"
                card = _model_card(self.model_config, cfg, self.sources, step)
                save_checkpoint(self.model, final, metrics={"step": step, **last}, card=card)
        finally:
            if progress is not None:
                progress.close()
            if logger is not None:
                logger.close()
            stop_request.restore()
        return TrainResult(step=step, interrupted=interrupted, final=final, best_val=self.best_val, last=last)

    def _should_stop(self, signum: int) -> bool:
        if not self.dist.enabled:
            return bool(signum)
        import torch.distributed as dist

        # Every rank must stop at the same step, whichever of them saw the signal.
        flag = torch.tensor([1 if signum else 0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def _checkpoint(self, step: int, last: dict[str, float], logger: MetricsLogger | None) -> None:
        if self.dist.is_main:
            val = self.validate()
            if val is not None and logger is not None:
                logger.log(step, val)
            self.save(step, val, last)
        if self.dist.enabled:
            import torch.distributed as dist

            dist.barrier()


def _first_difference(saved: Any, current: Any, prefix: str = "") -> str:
    if isinstance(saved, dict) and isinstance(current, dict):
        for key in sorted(set(saved) | set(current)):
            if saved.get(key) != current.get(key):
                return _first_difference(saved.get(key), current.get(key), f"{prefix}{key}.")
    return f"{prefix.rstrip('.') or 'value'}: saved {saved!r}, now {current!r}"


def _model_card(model_config: FICCConfig, config: PretrainConfig, sources: Sequence[str], step: int) -> str:
    o = model_config.obs
    names = ", ".join(Path(s).name for s in sources)
    return (
        "---\nlibrary_name: ficc-zoo\ntags: [ficc, world-model, atari, efficientzero]\n---\n"
        f"# FICC world model\n\nPretrained with `ficc pretrain` for {step} steps (batch {config.batch_size}, "
        f"{config.schedule} schedule) on: {names}.\n\nInput: {o.frame_stack} x {o.height}x{o.width} "
        f"{'gray' if o.grayscale else 'RGB'} frames, frame skip {o.frame_skip}; "
        f"{model_config.num_codes} latent actions.\n\n```python\nfrom ficc_zoo.model import FICCModel\n"
        "model = FICCModel.from_pretrained(PATH)\n```\n"
    )


__all__ = [
    "DistInfo",
    "Learner",
    "PretrainConfig",
    "TrainResult",
    "Trainer",
    "apply_config_overrides",
    "init_distributed",
    "learning_rate",
    "parse_train_override",
    "tune_glibc_malloc",
    "unused_parameters",
]
