"""Stable-Baselines3 integration: the pretrained FICC representation R as a policy's features extractor.

Two ways to use a FICC model with SB3:

- wrap the env (:func:`ficc_zoo.make_env`) and train any SB3 policy on latent states
  (``PPO("MlpPolicy", env)``); R stays frozen outside the policy;
- keep pixel observations (:func:`ficc_zoo.envs.make_atari_env`) and put R inside the policy with
  :class:`FICCFeaturesExtractor`, frozen or fine-tuned with the policy::

      policy_kwargs = {"features_extractor_class": FICCFeaturesExtractor,
                       "features_extractor_kwargs": {"model": "path/to/checkpoint", "trainable": False}}
      PPO("CnnPolicy", env, policy_kwargs=policy_kwargs)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from .errors import EnvError


class FICCFeaturesExtractor(BaseFeaturesExtractor):
    """R of a pretrained FICC model on pixel observations ``(C * stack, H, W)`` uint8.

    ``model``: a :class:`~ficc_zoo.model.FICCModel`, checkpoint directory or registered name (R is copied,
    the model itself is not modified). ``trainable=False`` freezes R, BatchNorm statistics included;
    ``True`` fine-tunes it with the policy. ``features_dim=None`` returns the flattened latent state;
    an integer adds a Linear + ReLU projection to that size (always trainable).

    SB3 divides image observations by 255 (``normalize_images=True``, its default), which is the input
    scale R was trained on; keep that setting.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        model: Any,
        trainable: bool = False,
        features_dim: int | None = None,
    ) -> None:
        from .wrappers import resolve_model

        net, _ = resolve_model(model, "cpu")
        cfg = net.config
        if not isinstance(observation_space, spaces.Box) or tuple(observation_space.shape) != cfg.obs.shape:
            raise EnvError(
                f"FICCFeaturesExtractor reads pixel observations of shape {cfg.obs.shape}, got "
                f"{observation_space}; build the env with "
                "ficc_zoo.envs.make_atari_env(env_id, model.config.obs, train=True)"
            )
        flat = math.prod(cfg.state_shape)
        super().__init__(observation_space, features_dim or flat)
        self.trainable = trainable
        self.representation = copy.deepcopy(net.representation).float()
        if not trainable:
            self.representation.requires_grad_(False)
            self.representation.eval()
        self.head: nn.Module = (
            nn.Sequential(nn.Linear(flat, features_dim), nn.ReLU())
            if features_dim is not None
            else nn.Identity()
        )

    def apply(self, fn: Callable[[nn.Module], None]) -> FICCFeaturesExtractor:
        # SB3's ActorCriticPolicy re-initialises every Linear / Conv2d of its extractor through apply()
        # (orthogonal init); the pretrained R must survive that, so apply() reaches the head only.
        self.head.apply(fn)
        fn(self)
        return self

    def train(self, mode: bool = True) -> FICCFeaturesExtractor:
        super().train(mode)
        if not self.trainable:
            # A frozen R keeps its pretrained BatchNorm statistics even while the policy trains.
            self.representation.eval()
        return self

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        state = self.representation(observations.float())
        return self.head(state.flatten(1))


__all__ = ["FICCFeaturesExtractor"]
