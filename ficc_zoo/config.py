"""Configuration of a FICC world model and of the observations it was trained on.

Configs are frozen dataclasses with named presets; a checkpoint stores its config in ``config.json``
so that it also carries the preprocessing (resolution, colour, stack, frame skip) it expects.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from .errors import ConfigError

#: Bumped when the meaning of a saved config changes; loading a newer version is refused.
CONFIG_FORMAT_VERSION = 1

PresetName = Literal["paper", "large", "tiny"]


@dataclass(frozen=True)
class ObsConfig:
    """How raw frames become model input: ``frame_stack`` frames of ``height x width``, RGB or gray."""

    height: int = 96
    width: int = 96
    grayscale: bool = False
    frame_stack: int = 4
    #: Agent steps per emulator frame group (Atari: 4, with max over the last 2 frames).
    frame_skip: int = 4

    @property
    def frame_channels(self) -> int:
        return 1 if self.grayscale else 3

    @property
    def channels(self) -> int:
        return self.frame_channels * self.frame_stack

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """Shape of one preprocessed frame, (H, W, C) uint8."""
        return (self.height, self.width, self.frame_channels)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of one model observation, (C * stack, H, W)."""
        return (self.channels, self.height, self.width)


@dataclass(frozen=True)
class FICCConfig:
    """A FICC world model: representation R, dynamics D, latent action generator (LAG), decoders, loss.

    Use :meth:`preset` for the named configurations:

    - ``paper``: Table 8 + Appendix D of the paper (96x96 RGB x4, state 64x6x6, EfficientZero R and D
      with one residual block each, LAG of D.1 with VQ over 20 codes of dimension 5, unroll 5).
    - ``large``: EZ-L of section 5.3, three residual blocks in R and D, otherwise ``paper``.
    - ``tiny``: a CPU preset, *not* from the paper: 64x64 grayscale x4, 32 channels, state 32x4x4,
      16-wide decoders, the released code's multi-scale difference loss, observation weight 0.1 and
      dead-code reset. It pretrains in minutes on two cores and is what the bundled models use.
    """

    obs: ObsConfig = field(default_factory=ObsConfig)
    #: Channels of the latent state (64 in EfficientZero).
    channels: int = 64
    #: Width of the first stride-2 stage of the EfficientZero DownSample stem (32 in EfficientZero).
    stem_channels: int = 32
    #: Residual blocks after the DownSample stem (1 in EZ / paper, 3 in EZ-L).
    repr_blocks: int = 1
    #: Residual blocks after the dynamics conv (1 in EZ / paper, 3 in EZ-L).
    dyn_blocks: int = 1
    #: Number of VQ codes K (latent actions) and their dimension D.
    num_codes: int = 20
    code_dim: int = 5
    #: Planes of the LAG's last conv before the flatten + Linear (5 in Appendix D.1: 5x6x6 -> 180).
    lag_planes: int = 5
    #: ``concat``: conv over [s_t, s_{t+1}] (Appendix D.1); ``sum``: conv(s_t) + conv(s_{t+1}) (released code).
    lag_input: Literal["concat", "sum"] = "concat"
    #: Normalise z_e with BatchNorm1d(affine=False) before quantisation (released code; not in the paper).
    lag_output_norm: bool = False
    #: Re-seed codes that fell out of use with random encoder outputs (not in the paper or the released
    #: code, which use neither EMA nor resets); keeps small CPU runs from collapsing onto few codes.
    dead_code_reset: bool = False
    #: False gives the LAG-D ablation (Table 4 / 6): z_e goes to D directly, no VQ bottleneck.
    quantize: bool = True
    #: Unroll length T (windows hold T + 1 observations).
    unroll_steps: int = 5
    #: VQ weight alpha and commitment weight beta of Eq. (2).
    vq_weight: float = 1.0
    commitment: float = 1.0
    #: Weights of the three terms of Eq. (1); 0 disables a term and its decoder (Table 3 ablations).
    consistency_weight: float = 1.0
    obs_weight: float = 1.0
    diff_weight: float = 1.0
    #: ``cosine``: -cos(s_hat, sg[s]) (paper); ``simsiam``: projection + prediction heads (released code).
    consistency: Literal["cosine", "simsiam"] = "cosine"
    #: SimSiam projection / prediction sizes (released code: 512 / 512 / 256).
    proj_hidden: int = 512
    proj_out: int = 512
    pred_hidden: int = 256
    #: ``signed``: one decoder predicting o_{t+1} - o_t (Gaussian NLL, paper);
    #: ``multiscale``: brightened / darkened maps at every decoder scale with BCE (released code).
    diff_decoder: Literal["signed", "multiscale"] = "signed"
    #: Width of the transposed-conv decoders (64 in Appendix D.1).
    decoder_channels: int = 64
    #: L1 penalty on initial and unrolled states (released code: 0.01).
    state_l1: float = 0.0
    #: Divide the non-VQ terms by T (released code) instead of summing them over the unroll (paper).
    average_over_unroll: bool = False
    #: BatchNorm momentum everywhere (0.1 as in EfficientZero).
    bn_momentum: float = 0.1
    format_version: int = CONFIG_FORMAT_VERSION

    def __post_init__(self) -> None:
        self.validate()

    # -- derived -------------------------------------------------------------------------------
    @property
    def state_size(self) -> int:
        """Spatial side of the latent state: the DownSample stem divides by 16 (96 -> 6, 84 -> 6)."""
        size = self.obs.height
        for _ in range(4):
            size = math.ceil(size / 2)
        return size

    @property
    def state_shape(self) -> tuple[int, int, int]:
        return (self.channels, self.state_size, self.state_size)

    @property
    def latent_dim(self) -> int:
        return self.code_dim

    # -- validation ----------------------------------------------------------------------------
    def validate(self) -> None:
        o = self.obs
        if o.height != o.width:
            raise ConfigError(f"obs.height={o.height} and obs.width={o.width} differ; use square frames")
        if o.height < 16:
            raise ConfigError(f"obs.height={o.height} is too small; use at least 16 pixels")
        if o.frame_stack < 1 or o.frame_skip < 1:
            raise ConfigError("obs.frame_stack and obs.frame_skip must be >= 1")
        if self.format_version > CONFIG_FORMAT_VERSION:
            raise ConfigError(
                f"config format_version {self.format_version} is newer than this ficc-zoo understands "
                f"({CONFIG_FORMAT_VERSION}); upgrade with `pip install -U ficc-zoo`"
            )
        positive = (
            "channels",
            "stem_channels",
            "num_codes",
            "code_dim",
            "lag_planes",
            "unroll_steps",
            "decoder_channels",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("repr_blocks", "dyn_blocks"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}={getattr(self, name)} must be >= 0")
        for name in (
            "vq_weight",
            "commitment",
            "consistency_weight",
            "obs_weight",
            "diff_weight",
            "state_l1",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}={getattr(self, name)} must be >= 0")
        if self.lag_input not in ("concat", "sum"):
            raise ConfigError(f"lag_input={self.lag_input!r}; use 'concat' or 'sum'")
        if self.consistency not in ("cosine", "simsiam"):
            raise ConfigError(f"consistency={self.consistency!r}; use 'cosine' or 'simsiam'")
        if self.diff_decoder not in ("signed", "multiscale"):
            raise ConfigError(f"diff_decoder={self.diff_decoder!r}; use 'signed' or 'multiscale'")

    # -- presets -------------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FICCConfig:
        """A named configuration (``paper``, ``large``, ``tiny``, ``released``) with field overrides."""
        base: dict[str, Any]
        if name == "paper":
            base = {}
        elif name == "large":
            base = {"repr_blocks": 3, "dyn_blocks": 3}
        elif name == "tiny":
            base = {
                "obs": ObsConfig(height=64, width=64, grayscale=True, frame_stack=4, frame_skip=4),
                "channels": 32,
                "stem_channels": 16,
                "decoder_channels": 16,
                # No BatchNorm on z_e (the released code's choice): in short runs the LAG's raw output
                # shrinks to a ~0.002 spread that the norm blows up into codes made of batch noise, and
                # in eval mode the drift of the running mean sends every transition to one code.
                "dead_code_reset": True,
                # Sparse changes (a paddle, a ball) give the signed MSE almost no gradient in a short
                # run; the released code's brightened / darkened BCE does, and a lighter observation
                # term keeps the pixel sum from drowning the other terms under gradient clipping.
                "diff_decoder": "multiscale",
                "obs_weight": 0.1,
            }
        elif name == "released":
            # The authors' released pretraining code (see README, "paper vs released code").
            base = {
                "obs": ObsConfig(height=84, width=84, grayscale=True, frame_stack=4, frame_skip=4),
                "lag_input": "sum",
                "lag_output_norm": True,
                "consistency": "simsiam",
                "diff_decoder": "multiscale",
                "state_l1": 0.01,
                "average_over_unroll": True,
            }
        else:
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        base.update(overrides)
        return cls.from_dict(base) if any(isinstance(v, dict) for v in base.values()) else cls(**base)

    # -- (de)serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FICCConfig:
        """Build a config from ``config.json`` content; unknown keys are an error, not silently dropped."""
        data = dict(data)
        version = data.get("format_version", CONFIG_FORMAT_VERSION)
        if not isinstance(version, int) or version > CONFIG_FORMAT_VERSION:
            raise ConfigError(
                f"config format_version {version} is newer than this ficc-zoo understands "
                f"({CONFIG_FORMAT_VERSION}); upgrade with `pip install -U ficc-zoo`"
            )
        obs = data.pop("obs", {})
        if isinstance(obs, dict):
            obs = _build(ObsConfig, obs, "obs.")
        return _build(cls, {**data, "obs": obs}, "")

    def with_overrides(self, **overrides: Any) -> FICCConfig:
        """A copy with fields replaced; ``obs`` may be a dict of ObsConfig fields."""
        obs = overrides.pop("obs", None)
        cfg = self
        if isinstance(obs, dict):
            cfg = replace(cfg, obs=_build(ObsConfig, {**dataclasses.asdict(cfg.obs), **obs}, "obs."))
        elif obs is not None:
            cfg = replace(cfg, obs=obs)
        unknown = set(overrides) - {f.name for f in fields(FICCConfig)}
        if unknown:
            raise ConfigError(f"unknown FICCConfig field(s) {sorted(unknown)}; see `ficc pretrain --help`")
        return replace(cfg, **overrides)


PRESETS: tuple[str, ...] = ("paper", "large", "tiny", "released")


def _build(cls: Any, data: dict[str, Any], prefix: str) -> Any:
    names = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ConfigError(
            f"unknown config field(s) {sorted(prefix + u for u in unknown)}; the file was written by a "
            "different ficc-zoo version or is not a FICC config"
        )
    try:
        return cls(**data)
    except TypeError as e:
        raise ConfigError(f"invalid config: {e}") from None


def parse_value(raw: str, default: Any) -> Any:
    """``raw`` as the type of ``default`` (bool accepts true/false/1/0/yes/no); ValueError if it is not."""
    if isinstance(default, bool):
        if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(raw)
        return raw.lower() in ("true", "1", "yes")
    if isinstance(default, int):
        return int(raw)
    if isinstance(default, float):
        return float(raw)
    return raw


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a ``key=value`` CLI override (``obs.height=84``, ``quantize=false``) into a typed pair."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key=value; e.g. --set num_codes=16")
    key, raw = text.split("=", 1)
    key = key.strip()
    target: Any = ObsConfig if key.startswith("obs.") else FICCConfig
    name = key.removeprefix("obs.")
    types = {f.name: f.type for f in fields(target)}
    if name not in types or name == "obs":
        raise ConfigError(f"unknown config field {key!r}; see the FICCConfig docs for the field names")
    default = getattr(target(), name) if target is ObsConfig else getattr(FICCConfig(), name)
    try:
        value = parse_value(raw, default)
    except ValueError:
        raise ConfigError(
            f"override {key}={raw!r} has the wrong type; expected {type(default).__name__}"
        ) from None
    return key, value


def apply_overrides(config: FICCConfig, overrides: list[str]) -> FICCConfig:
    """Apply ``key=value`` strings to a config (used by the CLI)."""
    top: dict[str, Any] = {}
    obs: dict[str, Any] = {}
    for text in overrides:
        key, value = parse_override(text)
        if key.startswith("obs."):
            obs[key[4:]] = value
        else:
            top[key] = value
    if obs:
        top["obs"] = obs
    return config.with_overrides(**top)
