"""EfficientZero configuration: network sizes, training schedule, replay, search, self-play, evaluation.

Network sizes derive from a :class:`~ficc_zoo.config.FICCConfig` (channels, stem, blocks, observation
format), so an agent fine-tuned from a FICC checkpoint has exactly the pretrained R and D. Presets:

- ``atari100k``: the EfficientZero reference (Atari 100k: 100k env steps, 120k learner steps, batch 256,
  lr 0.2 with warm-up and a x0.1 drop at 101k) on the paper-size network (96x96 RGB x4, state 64x6x6).
- ``atari50k``: FICC's fine-tuning budget (50k env steps, 60k learner steps), otherwise ``atari100k``.
- ``tiny``: a CPU budget, *not* from a paper: the FICC ``tiny`` network (64x64 gray x4, state 32x4x4),
  narrower heads, batch 64, 16 simulations, 20k env steps. Everything else as the reference.
- ``cartpole``: vector observations with the MLP variant, for fast validation on CartPole-v1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from ..config import FICCConfig, ObsConfig
from ..errors import ConfigError

EZ_PRESETS: tuple[str, ...] = ("atari50k", "atari100k", "tiny", "cartpole")


@dataclass(frozen=True)
class EZConfig:
    """Every constant of an EfficientZero run (see ``docs/efficientzero.md`` for where each comes from)."""

    # -- network --------------------------------------------------------------------------------
    obs: ObsConfig = field(default_factory=ObsConfig)
    #: > 0 selects the MLP variant for flat observations of this size (CartPole: 4).
    vector_obs_dim: int = 0
    channels: int = 64
    stem_channels: int = 32
    repr_blocks: int = 1
    dyn_blocks: int = 1
    pred_blocks: int = 1
    #: Channels of the 1x1 convs in front of the value, policy and value-prefix heads.
    reduced_channels: int = 16
    lstm_hidden: int = 512
    head_hidden: int = 32
    #: Categorical support -S..S of h(value) and h(value prefix).
    value_support: int = 300
    proj_hidden: int = 1024
    proj_out: int = 1024
    pred_hidden: int = 512
    #: MLP variant: width of the hidden layers and size of the latent state.
    mlp_hidden: int = 128
    state_dim: int = 64
    bn_momentum: float = 0.1
    # -- schedule -------------------------------------------------------------------------------
    env_steps: int = 100_000
    learner_steps: int = 120_000
    batch_size: int = 256
    unroll_steps: int = 5
    td_steps: int = 5
    #: Adaptive TD horizon: td = clip(td_steps - age // auto_td_steps, 1, td_steps); 0 disables it.
    auto_td_steps: int = 30_000
    #: Discount per agent step (EfficientZero: 0.997 ** frame_skip on Atari).
    discount: float = 0.997**4
    lstm_horizon: int = 5
    # -- optimiser ------------------------------------------------------------------------------
    optimizer: Literal["sgd", "adam"] = "sgd"
    lr: float = 0.2
    #: Learning rate of pretrained R and D when fine-tuning from FICC (appendix C).
    lr_pretrained: float = 0.05
    #: ``ez``: linear warm-up then x``lr_decay_rate`` at ``lr_decay_steps``; ``constant``: FICC fine-tuning.
    lr_schedule: Literal["ez", "constant"] = "ez"
    lr_warmup_steps: int = 1000
    lr_decay_steps: int = 101_000
    lr_decay_rate: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    # -- losses ---------------------------------------------------------------------------------
    value_loss_weight: float = 0.25
    value_prefix_loss_weight: float = 1.0
    policy_loss_weight: float = 1.0
    consistency_loss_weight: float = 2.0
    #: Gradient through the latent state is scaled by this at every unroll step.
    hidden_grad_scale: float = 0.5
    augmentation: bool = True
    aug_pad: int = 4
    aug_intensity: float = 0.05
    # -- target / weight refresh ----------------------------------------------------------------
    target_update_interval: int = 200
    selfplay_update_interval: int = 100
    # -- replay ---------------------------------------------------------------------------------
    replay_capacity: int = 1_000_000
    block_size: int = 400
    priority_alpha: float = 0.6
    priority_beta: float = 0.4
    priority_eps: float = 1e-6
    #: zlib level of stored frames (0: raw); frames of image observations only.
    compress_level: int = 1
    #: Fraction of policy targets recomputed by a fresh search with the target network.
    reanalyze_ratio: float = 0.99
    # -- search ---------------------------------------------------------------------------------
    num_simulations: int = 50
    pb_c_base: float = 19652.0
    pb_c_init: float = 1.25
    root_dirichlet_alpha: float = 0.3
    root_exploration_fraction: float = 0.25
    # -- self-play ------------------------------------------------------------------------------
    num_envs: int = 4
    random_steps: int = 2000
    #: Visit-count temperatures and the fractions of training after which each later one applies.
    temperatures: tuple[float, ...] = (1.0, 0.5, 0.25)
    temperature_milestones: tuple[float, ...] = (0.5, 0.75)
    max_episode_steps: int = 3000
    #: FICC: rebuild the action adapter every this many transitions.
    adapter_interval: int = 1000
    # -- evaluation / bookkeeping ---------------------------------------------------------------
    eval_episodes: int = 32
    eval_envs: int = 8
    eval_max_episode_steps: int = 27_000
    #: Evaluate every this many env steps (0: only at the end).
    eval_interval: int = 10_000
    #: Write a resumable checkpoint every this many env steps (0: only at the end).
    checkpoint_interval: int = 10_000
    log_interval: int = 100

    def __post_init__(self) -> None:
        self.validate()

    # -- derived --------------------------------------------------------------------------------
    @property
    def is_vector(self) -> bool:
        return self.vector_obs_dim > 0

    @property
    def state_size(self) -> int:
        """Spatial side of the latent state (the DownSample stem divides by 16)."""
        return FICCConfig(obs=self.obs).state_size if not self.is_vector else 1

    @property
    def support_size(self) -> int:
        return 2 * self.value_support + 1

    @property
    def replay_ratio(self) -> float:
        """Learner steps per env step after the random warm-up."""
        return self.learner_steps / max(1, self.env_steps - self.random_steps)

    def validate(self) -> None:
        positive = (
            "channels",
            "stem_channels",
            "reduced_channels",
            "lstm_hidden",
            "head_hidden",
            "value_support",
            "proj_hidden",
            "proj_out",
            "pred_hidden",
            "mlp_hidden",
            "state_dim",
            "env_steps",
            "learner_steps",
            "batch_size",
            "unroll_steps",
            "td_steps",
            "lstm_horizon",
            "target_update_interval",
            "selfplay_update_interval",
            "replay_capacity",
            "block_size",
            "num_simulations",
            "num_envs",
            "max_episode_steps",
            "adapter_interval",
            "eval_episodes",
            "eval_envs",
            "eval_max_episode_steps",
            "log_interval",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"EZConfig.{name}={getattr(self, name)} must be >= 1")
        for name in ("repr_blocks", "dyn_blocks", "pred_blocks", "random_steps", "auto_td_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"EZConfig.{name}={getattr(self, name)} must be >= 0")
        if self.random_steps >= self.env_steps:
            raise ConfigError(
                f"random_steps={self.random_steps} must be below env_steps={self.env_steps}; "
                "lower random_steps or raise --env-steps"
            )
        if not 0.0 <= self.reanalyze_ratio <= 1.0:
            raise ConfigError(f"reanalyze_ratio={self.reanalyze_ratio} must lie in [0, 1]")
        if not 0.0 < self.discount <= 1.0:
            raise ConfigError(f"discount={self.discount} must lie in (0, 1]")
        if len(self.temperatures) != len(self.temperature_milestones) + 1:
            raise ConfigError("temperatures needs exactly one more entry than temperature_milestones")
        if self.optimizer not in ("sgd", "adam"):
            raise ConfigError(f"optimizer={self.optimizer!r}; use 'sgd' or 'adam'")
        if self.lr_schedule not in ("ez", "constant"):
            raise ConfigError(f"lr_schedule={self.lr_schedule!r}; use 'ez' or 'constant'")
        if not 0 <= self.compress_level <= 9:
            raise ConfigError(f"compress_level={self.compress_level} must lie in [0, 9]")
        if self.block_size < self.unroll_steps + self.td_steps:
            raise ConfigError("block_size must be at least unroll_steps + td_steps")

    # -- presets --------------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, ficc: FICCConfig | None = None, **overrides: Any) -> EZConfig:
        """A named preset; ``ficc`` (a pretrained model's config) fixes the network and observations."""
        base: dict[str, Any]
        if name == "atari100k":
            base = {}
        elif name == "atari50k":
            base = {"env_steps": 50_000, "learner_steps": 60_000}
        elif name == "tiny":
            base = {
                "reduced_channels": 8,
                "lstm_hidden": 128,
                "proj_hidden": 256,
                "proj_out": 256,
                "pred_hidden": 128,
                "env_steps": 20_000,
                "learner_steps": 12_000,
                "batch_size": 64,
                "num_simulations": 16,
                "random_steps": 1000,
                "num_envs": 4,
                "auto_td_steps": 6_000,
                "eval_episodes": 8,
                "eval_envs": 4,
                "eval_max_episode_steps": 4500,
                "eval_interval": 5_000,
                "checkpoint_interval": 5_000,
                "lr_warmup_steps": 500,
                "lr_decay_steps": 100_000,
                "replay_capacity": 200_000,
            }
            if ficc is None:
                ficc = FICCConfig.preset("tiny")
        elif name == "cartpole":
            base = {
                "obs": ObsConfig(height=16, width=16, grayscale=True, frame_stack=1, frame_skip=1),
                "vector_obs_dim": 4,
                "mlp_hidden": 128,
                "state_dim": 64,
                "lstm_hidden": 64,
                "head_hidden": 64,
                "value_support": 25,
                "proj_hidden": 128,
                "proj_out": 128,
                "pred_hidden": 64,
                "env_steps": 20_000,
                "learner_steps": 2_500,
                "batch_size": 64,
                "td_steps": 5,
                "auto_td_steps": 0,
                "discount": 0.997,
                "optimizer": "adam",
                "lr": 0.003,
                "lr_warmup_steps": 0,
                "lr_schedule": "constant",
                "weight_decay": 1e-4,
                "augmentation": False,
                "num_simulations": 16,
                # With 16 simulations over 2 actions the visit counts are flat: temperature 1 acts almost at
                # random, so the temperature drops earlier than in EfficientZero (measured: 3 of 3 seeds
                # end above 195 this way, 2 of 3 with the 50% / 75% schedule), and the target net is
                # refreshed every 100 steps because the whole run is only 2,500 steps.
                "temperature_milestones": (0.25, 0.5),
                "target_update_interval": 100,
                "num_envs": 8,
                "random_steps": 1000,
                "max_episode_steps": 500,
                "eval_episodes": 8,
                "eval_envs": 8,
                "eval_max_episode_steps": 500,
                "eval_interval": 2_500,
                "checkpoint_interval": 10_000,
                "replay_capacity": 100_000,
                "block_size": 200,
                "compress_level": 0,
            }
            ficc = None
        else:
            raise ConfigError(f"unknown EfficientZero preset {name!r}; choose one of {', '.join(EZ_PRESETS)}")
        if ficc is not None:
            base.update(network_from_ficc(ficc))
        elif name != "cartpole":
            base.update(network_from_ficc(FICCConfig.preset("paper")))
        base.update(overrides)
        return cls(**base)

    # -- (de)serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["temperatures"] = list(self.temperatures)
        data["temperature_milestones"] = list(self.temperature_milestones)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EZConfig:
        data = dict(data)
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(
                f"unknown EZConfig field(s) {sorted(unknown)}; the file is from another version"
            )
        obs = data.pop("obs", None)
        if isinstance(obs, dict):
            data["obs"] = ObsConfig(**obs)
        for key in ("temperatures", "temperature_milestones"):
            if key in data:
                data[key] = tuple(float(v) for v in data[key])
        try:
            return cls(**data)
        except TypeError as e:
            raise ConfigError(f"invalid EZConfig: {e}") from None

    def with_overrides(self, **overrides: Any) -> EZConfig:
        unknown = set(overrides) - {f.name for f in fields(EZConfig)}
        if unknown:
            raise ConfigError(f"unknown EZConfig field(s) {sorted(unknown)}")
        return replace(self, **overrides)


def network_from_ficc(ficc: FICCConfig) -> dict[str, Any]:
    """The EZConfig fields that make R and D identical to a FICC model's (state dicts load 1:1)."""
    return {
        "obs": ficc.obs,
        "channels": ficc.channels,
        "stem_channels": ficc.stem_channels,
        "repr_blocks": ficc.repr_blocks,
        "dyn_blocks": ficc.dyn_blocks,
        "bn_momentum": ficc.bn_momentum,
        "discount": 0.997**ficc.obs.frame_skip,
    }


__all__ = ["EZ_PRESETS", "EZConfig", "network_from_ficc"]
