"""Gymnasium wrappers that serve a pretrained FICC model's latent states and latent actions.

:class:`FICCWrapper` (one env) and :class:`FICCVectorWrapper` (a ``gymnasium.vector.VectorEnv``) turn
pixel observations ``(C * stack, H, W)`` uint8 into latent states ``R(o)`` (float32 ``state_shape``).
At every step they also label the transition with the LAG's latent action ``k = LAG(s_t, s_{t+1})``,
count ``(a_t, k)`` in an :class:`~ficc_zoo.adapter.ActionAdapter`, and rebuild the adapter every
``adapter_every`` transitions (1,000 in the paper). ``info`` carries

- ``latent_action``: the inferred code of this transition (``-1`` where there is none: the reset step
  of a vector sub-env),
- ``adapter_code``: ``M(a_t)``, the code the adapter assigns to the real action (``-1`` until built).

``infer_latent_actions=False`` skips the LAG for agents that only want latent states. In
latent-action mode the agent acts in ``Discrete(K)``; codes go to real actions through the inverse
adapter (LAPO-style control in latent space). Build these wrappers with :func:`ficc_zoo.make_env`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from .adapter import ActionAdapter
from .errors import EnvError

if TYPE_CHECKING:
    from .model import FICCModel

#: Transitions between two adapter rebuilds, as in the paper.
DEFAULT_ADAPTER_EVERY = 1000


def resolve_model(
    model: Any, device: str | torch.device | None = None
) -> tuple[FICCModel, dict[str, Any] | None]:
    """A :class:`FICCModel` and its saved ``adapter.json`` content (or None) from a model, path or name.

    A checkpoint directory is loaded directly; any other string goes through
    :func:`ficc_zoo.registry.load` (registered names, ``ORG/REPO[@REV]``). A model instance is used as
    it is, moved to ``device`` only when one is given.
    """
    from .checkpoint import ADAPTER_NAME, load_checkpoint, read_json_file
    from .model import FICCModel

    if isinstance(model, FICCModel):
        return (model.to(device) if device is not None else model), None
    if not isinstance(model, (str, os.PathLike)):
        raise EnvError(
            f"model must be a FICCModel, a checkpoint directory or a registered name, not "
            f"{type(model).__name__}"
        )
    dev = device if device is not None else "cpu"
    path = Path(model).expanduser()
    if path.is_dir():
        return load_checkpoint(path, device=dev), read_json_file(path, ADAPTER_NAME)
    from . import registry

    return registry.load(os.fspath(model), device=dev), registry.load_adapter(os.fspath(model))


def saved_adapter(data: dict[str, Any], model: Any) -> ActionAdapter:
    """A checkpoint's own adapter.json content as an adapter; a damaged file is named in the error."""
    from .checkpoint import ADAPTER_NAME
    from .errors import CheckpointError

    try:
        return ActionAdapter.from_dict(data)
    except CheckpointError as e:
        raise CheckpointError(
            f"{ADAPTER_NAME} of {model}: {e}; delete that file to fit a new adapter"
        ) from None


def _resolve_adapter(adapter: Any, num_actions: int, num_codes: int, allow_sharing: bool) -> ActionAdapter:
    if isinstance(adapter, ActionAdapter):
        result = adapter
    elif isinstance(adapter, dict):
        result = ActionAdapter.from_dict(adapter)
    elif isinstance(adapter, (str, os.PathLike)):
        result = ActionAdapter.load(adapter)
    elif adapter is None:
        return ActionAdapter(num_actions, num_codes, allow_sharing=allow_sharing)
    else:
        raise EnvError(
            f"adapter must be an ActionAdapter, a path to adapter.json or None, not {type(adapter).__name__}"
        )
    if (result.num_actions, result.num_codes) != (num_actions, num_codes):
        raise EnvError(
            f"the adapter maps {result.num_actions} actions to {result.num_codes} codes but the env has "
            f"{num_actions} actions and the model {num_codes} codes; pass adapter=None to fit a new one"
        )
    return result


def _check_action_space(space: gym.Space[Any], num_codes: int, allow_sharing: bool) -> int:
    if not isinstance(space, spaces.Discrete):
        raise EnvError(
            f"action space {space} is not Discrete; FICC's adapter maps discrete actions to latent codes "
            "(discretise continuous actions first)"
        )
    if int(space.start) != 0:
        raise EnvError(f"action space {space} starts at {space.start}; wrap it so actions start at 0")
    n = int(space.n)
    if n > num_codes and not allow_sharing:
        raise EnvError(
            f"the env has {n} actions but the model only {num_codes} latent codes; pass allow_sharing=True "
            "to let actions share codes, or use a model with a larger codebook"
        )
    return n


class _LatentCore:
    """What the single and vector wrappers share: the model on its device, the adapter, the counters."""

    def __init__(
        self,
        obs_space: gym.Space[Any],
        action_space: gym.Space[Any],
        model: FICCModel,
        adapter: Any,
        adapter_every: int,
        allow_sharing: bool,
        infer_latent_actions: bool = True,
    ) -> None:
        cfg = model.config
        expected = spaces.Box(0, 255, cfg.obs.shape, np.uint8)
        if not (isinstance(obs_space, spaces.Box) and obs_space.shape == cfg.obs.shape):
            raise EnvError(
                f"observation space {obs_space} does not fit the model, which reads {expected}; build the "
                "env with ficc_zoo.make_env (it applies the model's preprocessing)"
            )
        if adapter_every < 1:
            raise EnvError(f"adapter_every={adapter_every} must be >= 1")
        self.model = model.eval()
        self.device = next(model.parameters()).device
        self.num_actions = _check_action_space(action_space, cfg.num_codes, allow_sharing)
        self.adapter = _resolve_adapter(adapter, self.num_actions, cfg.num_codes, allow_sharing)
        self.adapter_every = adapter_every
        self.infer_latent_actions = infer_latent_actions
        self.since_build = 0
        self.state_space = spaces.Box(-np.inf, np.inf, cfg.state_shape, np.float32)

    @torch.inference_mode()
    def encode(self, obs: np.ndarray) -> torch.Tensor:
        """R(o) for a batch (N, C*stack, H, W) of uint8 observations, on the model's device."""
        x = torch.from_numpy(np.ascontiguousarray(obs))
        if self.device.type == "cuda":
            x = x.pin_memory().to(self.device, non_blocking=True)
        return self.model.encode(x)

    @torch.inference_mode()
    def latent_codes(self, state: torch.Tensor, next_state: torch.Tensor) -> np.ndarray:
        if not self.infer_latent_actions:
            return np.full(state.shape[0], -1, dtype=np.int64)
        if state.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        return self.model.infer_latent_action(state, next_state).code.cpu().numpy().astype(np.int64)

    def count(self, actions: np.ndarray, codes: np.ndarray) -> None:
        """Count transitions and rebuild M every ``adapter_every`` of them."""
        if not self.infer_latent_actions:
            return
        self.adapter.update(actions, codes)
        self.since_build += int(codes.size)
        if self.since_build >= self.adapter_every:
            self.adapter.build()
            self.since_build = 0

    def adapter_codes(self, actions: np.ndarray) -> np.ndarray:
        if not self.adapter.is_built:
            return np.full(actions.shape, -1, dtype=np.int64)
        return self.adapter.codes_for(actions)

    def real_actions(self, codes: np.ndarray) -> np.ndarray:
        codes = np.asarray(codes)
        if codes.size and (codes.min() < 0 or codes.max() >= self.adapter.num_codes):
            raise EnvError(f"latent actions must lie in [0, {self.adapter.num_codes}), got {codes.tolist()}")
        return self.adapter.actions_for(codes.astype(np.int64))

    @staticmethod
    def as_numpy(state: torch.Tensor) -> np.ndarray:
        return state.float().cpu().numpy()


class FICCWrapper(gym.Wrapper[Any, Any, np.ndarray, Any], gym.utils.RecordConstructorArgs):
    """One env whose observations are FICC latent states (optionally with the pixels too).

    ``env`` must emit the model's observations, ``(C * stack, H, W)`` uint8 (see :func:`ficc_zoo.make_env`).
    The model is put in eval mode and runs on its own device.
    """

    def __init__(
        self,
        env: gym.Env[np.ndarray, Any],
        model: FICCModel,
        *,
        adapter: Any = None,
        adapter_every: int = DEFAULT_ADAPTER_EVERY,
        latent_actions: bool = False,
        include_pixels: bool = False,
        allow_sharing: bool = False,
        infer_latent_actions: bool = True,
    ) -> None:
        super().__init__(env)
        self.core = _LatentCore(
            env.observation_space,
            env.action_space,
            model,
            adapter,
            adapter_every,
            allow_sharing,
            infer_latent_actions,
        )
        # `env.spec.make()` (used by Gymnasium's checker) rebuilds the wrapper with a copy of the adapter.
        gym.utils.RecordConstructorArgs.__init__(
            self,
            model=model,
            adapter=self.core.adapter.to_dict(),
            adapter_every=adapter_every,
            latent_actions=latent_actions,
            include_pixels=include_pixels,
            allow_sharing=allow_sharing,
            infer_latent_actions=infer_latent_actions,
        )
        self.latent_actions = latent_actions
        self.include_pixels = include_pixels
        self.observation_space = (
            spaces.Dict({"latent": self.core.state_space, "pixels": env.observation_space})
            if include_pixels
            else self.core.state_space
        )
        if latent_actions:
            self.action_space = spaces.Discrete(model.config.num_codes)
        self._state: torch.Tensor | None = None

    @property
    def adapter(self) -> ActionAdapter:
        return self.core.adapter

    @property
    def model(self) -> FICCModel:
        return self.core.model

    def _observe(self, pixels: np.ndarray, state: torch.Tensor) -> Any:
        latent = self.core.as_numpy(state[0])
        if self.include_pixels:
            return {"latent": latent, "pixels": pixels}
        return latent

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None and self.latent_actions:
            self.action_space.seed(seed)
        self._state = self.core.encode(np.asarray(obs)[None])
        return self._observe(obs, self._state), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        real = int(self.core.real_actions(np.asarray([action]))[0]) if self.latent_actions else int(action)
        obs, reward, terminated, truncated, info = self.env.step(real)
        state = self.core.encode(np.asarray(obs)[None])
        code = self.core.latent_codes(self._state, state)
        actions = np.asarray([real], dtype=np.int64)
        self.core.count(actions, code)
        info = dict(info)
        info["latent_action"] = int(code[0])
        info["adapter_code"] = int(self.core.adapter_codes(actions)[0])
        if self.latent_actions:
            info["real_action"] = real
        self._state = state
        return self._observe(obs, state), reward, terminated, truncated, info


class FICCVectorWrapper(VectorWrapper):
    """A vector env whose observations are FICC latent states; all sub-envs encode in one forward pass.

    Autoreset follows the wrapped env's ``metadata["autoreset_mode"]``: with ``NEXT_STEP`` (Gymnasium's
    and ale-py's default) the step after an episode end only resets that sub-env, so no latent action
    is inferred and nothing is counted for it; with ``SAME_STEP`` the transition goes to
    ``info["final_obs"]``; with ``DISABLED`` partial resets (``options={"reset_mask": ...}``) re-encode
    only the reset sub-envs.
    """

    def __init__(
        self,
        env: VectorEnv,
        model: FICCModel,
        *,
        adapter: Any = None,
        adapter_every: int = DEFAULT_ADAPTER_EVERY,
        latent_actions: bool = False,
        include_pixels: bool = False,
        allow_sharing: bool = False,
        infer_latent_actions: bool = True,
    ) -> None:
        super().__init__(env)
        self.core = _LatentCore(
            env.single_observation_space,
            env.single_action_space,
            model,
            adapter,
            adapter_every,
            allow_sharing,
            infer_latent_actions,
        )
        self.latent_actions = latent_actions
        self.include_pixels = include_pixels
        single: gym.Space[Any] = (
            spaces.Dict({"latent": self.core.state_space, "pixels": env.single_observation_space})
            if include_pixels
            else self.core.state_space
        )
        self.single_observation_space = single
        self.observation_space = batch_space(single, self.num_envs)
        if latent_actions:
            self.single_action_space = spaces.Discrete(model.config.num_codes)
            self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.autoreset_mode = AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))
        self._state: torch.Tensor | None = None
        self._resetting = np.zeros(self.num_envs, dtype=bool)

    @property
    def adapter(self) -> ActionAdapter:
        return self.core.adapter

    @property
    def model(self) -> FICCModel:
        return self.core.model

    def _observe(self, pixels: np.ndarray, state: torch.Tensor) -> Any:
        latent = self.core.as_numpy(state)
        if self.include_pixels:
            return {"latent": latent, "pixels": pixels}
        return latent

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        obs = np.asarray(obs)
        if seed is not None and self.latent_actions:
            self.action_space.seed(seed)
        mask = None if options is None else options.get("reset_mask")
        if mask is not None and self._state is not None:
            mask = np.asarray(mask, dtype=bool)
            self._state[torch.from_numpy(mask).to(self._state.device)] = self.core.encode(obs[mask])
            self._resetting[mask] = False
        else:
            self._state = self.core.encode(obs)
            self._resetting[:] = False
        return self._observe(obs, self._state), info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        acts = np.asarray(actions)
        real = self.core.real_actions(acts) if self.latent_actions else acts.astype(np.int64)
        obs, rewards, terminations, truncations, info = self.env.step(real)
        obs = np.asarray(obs)
        state = self.core.encode(obs)
        # A transition exists for every sub-env except those whose step was an autoreset.
        valid = ~self._resetting
        target = state
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            done = np.logical_or(terminations, truncations)
            if done.any() and "final_obs" in info:
                target = state.clone()
                finals = np.stack([np.asarray(info["final_obs"][i]) for i in np.flatnonzero(done)])
                target[torch.from_numpy(done).to(state.device)] = self.core.encode(finals)
        codes = np.full(self.num_envs, -1, dtype=np.int64)
        if valid.all():
            codes[:] = self.core.latent_codes(self._state, target)
        else:
            idx = torch.from_numpy(np.flatnonzero(valid)).to(state.device)
            codes[valid] = self.core.latent_codes(self._state[idx], target[idx])
        self.core.count(real[valid], codes[valid])
        adapter_codes = np.full(self.num_envs, -1, dtype=np.int64)
        adapter_codes[valid] = self.core.adapter_codes(real[valid])
        info = dict(info)
        info["latent_action"], info["_latent_action"] = codes, codes >= 0
        info["adapter_code"], info["_adapter_code"] = adapter_codes, valid & (adapter_codes >= 0)
        if self.latent_actions:
            info["real_action"], info["_real_action"] = real, np.ones(self.num_envs, dtype=bool)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._resetting = np.logical_or(terminations, truncations)
        self._state = state
        return self._observe(obs, state), rewards, terminations, truncations, info


__all__ = ["DEFAULT_ADAPTER_EVERY", "FICCVectorWrapper", "FICCWrapper", "resolve_model"]
