"""Environment builders that produce exactly the observations a FICC model was trained on.

Atari follows the EfficientZero protocol (``shared/spec/efficientzero.md``) using what Gymnasium and
ale-py already provide: ``{Game}NoFrameskip-v4``, up to ``noop_max`` no-op resets, frame skip with a max
over the last two frames, INTER_AREA resize, grayscale or RGB per :class:`~ficc_zoo.config.ObsConfig`,
a stack of frames. Training adds life loss as episode end (the game itself continues, as in the DQN
``EpisodicLifeEnv``), sign-clipped rewards and 3,000-step episodes; testing is the full game, up to
27,000 steps. Every builder returns observations as ``(C * stack, H, W)`` uint8, ``ObsConfig.shape``.

The single env (Gymnasium wrappers) and the vector env (``ale_py.vector_env.AtariVectorEnv``) give
pixel-identical observations for the same emulator state: both zero-pad the stack after a real reset
and keep it across a lost life; episode limits count emulator frames, no-op frames included.

Other environments with image observations go through :func:`ficc_zoo.preprocess.preprocess_frame`
(the one place where pixels are converted) and the same stacking.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv, VectorObservationWrapper
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers import FrameStackObservation, TransformObservation

from .config import ObsConfig
from .errors import EnvError

#: Agent steps per episode in the EfficientZero protocol (training / testing).
TRAIN_MAX_EPISODE_STEPS = 3000
TEST_MAX_EPISODE_STEPS = 27000

VectorBackend = Literal["auto", "ale", "sync", "async"]

_V4 = re.compile(r"^(?P<game>[A-Z][A-Za-z0-9]*)NoFrameskip-v4$")
_V5 = re.compile(r"^ALE/(?P<game>[A-Z][A-Za-z0-9]*)-v5$")
_OTHER_ALE = re.compile(r"^(ALE/)?(?P<game>[A-Z][A-Za-z0-9]*?)(Deterministic)?-v[045]$")


@dataclass(frozen=True)
class AtariGame:
    """An Atari game id, parsed: the Gymnasium id to make and the ROM name ale-py's vector env wants."""

    env_id: str
    game: str
    rom: str
    #: True for ``ALE/*-v5`` ids, whose sticky actions and built-in frame skip are switched off.
    v5: bool


def _rom_name(game: str) -> str:
    # "MsPacman" -> "ms_pacman", "UpNDown" -> "up_n_down": ale-py's ROM ids are snake case.
    return re.sub(r"(?<!^)(?=[A-Z])", "_", game).lower()


def _known_roms() -> set[str]:
    from ale_py import roms

    return set(roms.get_all_rom_ids())


def parse_atari_id(env_id: str) -> AtariGame | None:
    """The Atari game behind ``env_id``, or None when it is not an Atari id."""
    for pattern, v5 in ((_V4, False), (_V5, True)):
        m = pattern.match(env_id)
        if m:
            game = m.group("game")
            rom = _rom_name(game)
            if rom not in _known_roms():
                raise EnvError(
                    f"{env_id}: ale-py has no ROM {rom!r}; check the game name (e.g. MsPacmanNoFrameskip-v4)"
                )
            return AtariGame(env_id, game, rom, v5)
    m = _OTHER_ALE.match(env_id)
    if m and _rom_name(m.group("game")) in _known_roms():
        raise EnvError(
            f"{env_id} skips frames or repeats actions by itself, which the EfficientZero protocol does not; "
            f"use {m.group('game')}NoFrameskip-v4"
        )
    return None


def is_atari(env_id: str) -> bool:
    """Whether ``env_id`` names an Atari game this module builds with the EfficientZero protocol."""
    return parse_atari_id(env_id) is not None


def _require_atari(env_id: str) -> AtariGame:
    game = parse_atari_id(env_id)
    if game is None:
        raise EnvError(
            f"{env_id!r} is not an Atari id; use {{Game}}NoFrameskip-v4, e.g. BreakoutNoFrameskip-v4"
        )
    return game


def _episode_steps(train: bool, max_episode_steps: int | None) -> int:
    steps = (
        max_episode_steps
        if max_episode_steps is not None
        else (TRAIN_MAX_EPISODE_STEPS if train else TEST_MAX_EPISODE_STEPS)
    )
    if steps < 1:
        raise EnvError(f"max_episode_steps={steps} must be >= 1")
    return steps


def _stack_space(obs: ObsConfig) -> spaces.Box:
    return spaces.Box(0, 255, obs.shape, np.uint8)


def _to_channels(stacked: np.ndarray, obs: ObsConfig) -> np.ndarray:
    """(stack, H, W) or (stack, H, W, C) [optionally with a leading batch axis] -> (..., C * stack, H, W)."""
    if not obs.grayscale:
        stacked = np.moveaxis(stacked, -1, -3)
    lead = stacked.shape[: stacked.ndim - (3 if obs.grayscale else 4)]
    return np.ascontiguousarray(stacked.reshape(*lead, *obs.shape))


class EpisodicLife(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """A lost life ends the episode but not the game: ``reset()`` then plays one NOOP and goes on.

    The DQN / EfficientZero ``EpisodicLifeEnv`` semantics (as in SB3's), except that ``reset(seed=...)``
    always restarts the game so that seeding stays reproducible.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        self._lives = 0
        self._game_over = True

    def _ale_lives(self) -> int:
        return int(self.env.unwrapped.ale.lives())  # type: ignore[attr-defined]

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._game_over = terminated or truncated
        lives = self._ale_lives()
        # lives > 0: some games sit at 0 lives for a few frames before the real game over.
        if 0 < lives < self._lives:
            terminated = True
        self._lives = lives
        return obs, reward, terminated, truncated, info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self._game_over or seed is not None:
            obs, info = self.env.reset(seed=seed, options=options)
        else:
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(options=options)
        self._game_over = False
        self._lives = self._ale_lives()
        return obs, info


def _stacked_env(env: gym.Env, obs: ObsConfig) -> gym.Env:
    """Stack ``obs.frame_stack`` frames (zero padding after a reset) and lay them out as (C*stack, H, W)."""
    env = FrameStackObservation(env, obs.frame_stack, padding_type="zero")
    return TransformObservation(env, lambda o: _to_channels(np.asarray(o), obs), _stack_space(obs))


def make_atari_env(
    env_id: str,
    obs: ObsConfig,
    *,
    train: bool,
    seed: int | None = None,
    noop_max: int = 30,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
) -> gym.Env:
    """One Atari env with the EfficientZero protocol; observations ``obs.shape`` uint8.

    ``train=True``: life loss ends an episode (the game goes on), rewards are clipped to their sign,
    episodes last at most 3,000 steps. ``train=False``: the full game, raw rewards, up to 27,000 steps.
    ``seed`` seeds the first reset and the action space.
    """
    import ale_py
    from gymnasium.wrappers import AtariPreprocessing, TransformReward

    game = _require_atari(env_id)
    gym.register_envs(ale_py)
    steps = _episode_steps(train, max_episode_steps)
    kwargs: dict[str, Any] = {"render_mode": render_mode, "max_episode_steps": steps * obs.frame_skip}
    if game.v5:
        warnings.warn(
            f"{env_id}: forcing repeat_action_probability=0 and frameskip=1 so that it follows the "
            f"EfficientZero protocol; {game.game}NoFrameskip-v4 is the same game without this override",
            stacklevel=2,
        )
        kwargs.update(repeat_action_probability=0.0, frameskip=1, full_action_space=False)
    env = gym.make(env_id, **kwargs)
    env = AtariPreprocessing(
        env,
        noop_max=noop_max,
        frame_skip=obs.frame_skip,
        screen_size=obs.height,
        terminal_on_life_loss=False,
        grayscale_obs=obs.grayscale,
    )
    env = _stacked_env(env, obs)
    if train:
        env = EpisodicLife(env)
        env = TransformReward(env, lambda r: float(np.sign(float(r))))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def make_atari_vector_env(
    env_id: str,
    obs: ObsConfig,
    num_envs: int,
    *,
    train: bool,
    seed: int | None = None,
    noop_max: int = 30,
    max_episode_steps: int | None = None,
    backend: VectorBackend = "auto",
    num_threads: int | None = None,
) -> VectorEnv:
    """``num_envs`` Atari envs with the protocol of :func:`make_atari_env`, observations (N, *obs.shape).

    ``backend``: ``ale`` (ale-py's C++ vector env, the ``auto`` choice), or Gymnasium's ``sync`` /
    ``async`` vector envs over :func:`make_atari_env`. All use next-step autoreset. ``seed`` seeds
    sub-env i with ``seed + i``. ``num_threads``: ale-py's worker threads (0: one per core); the default
    is 1 on machines with at most 2 cores, where more workers wait on the caller's own thread and
    torch's (measured: 786 vs 457 steps/s for 8 envs interleaved with encoding), else 0.
    """
    if num_envs < 1:
        raise EnvError(f"num_envs={num_envs} must be >= 1")
    game = _require_atari(env_id)
    steps = _episode_steps(train, max_episode_steps)
    if backend not in ("auto", "ale", "sync", "async"):
        raise EnvError(f"backend={backend!r}; use auto, ale, sync or async")
    venv: VectorEnv
    if backend in ("auto", "ale"):
        from ale_py.vector_env import AtariVectorEnv

        if game.v5:
            warnings.warn(
                f"{env_id}: the vector env runs without sticky actions and with frame skip "
                f"{obs.frame_skip}, the EfficientZero protocol",
                stacklevel=2,
            )
        venv = AtariVectorEnv(
            game.rom,
            num_envs,
            num_threads=_ale_threads(num_threads),
            max_num_frames_per_episode=steps * obs.frame_skip,
            repeat_action_probability=0.0,
            img_height=obs.height,
            img_width=obs.width,
            grayscale=obs.grayscale,
            stack_num=obs.frame_stack,
            frameskip=obs.frame_skip,
            maxpool=True,
            noop_max=noop_max,
            # life_loss_info ends the episode on a lost life but lets the game go on (EpisodicLifeEnv);
            # episodic_life would restart the game instead.
            episodic_life=False,
            life_loss_info=train,
            reward_clipping=train,
            use_fire_reset=False,
        )
        venv = VectorChannels(venv, obs)
    else:

        def factory(i: int) -> Callable[[], gym.Env]:
            return lambda: make_atari_env(
                env_id, obs, train=train, noop_max=noop_max, max_episode_steps=steps
            )

        fns = [factory(i) for i in range(num_envs)]
        venv = gym.vector.SyncVectorEnv(fns) if backend == "sync" else gym.vector.AsyncVectorEnv(fns)
    if seed is not None:
        venv.reset(seed=seed)
        venv.action_space.seed(seed)
    return venv


def _ale_threads(requested: int | None) -> int:
    if requested is not None:
        return requested
    return 1 if (os.cpu_count() or 1) <= 2 else 0


class VectorChannels(VectorObservationWrapper):
    """ale-py's (N, stack, H, W[, 3]) observations as (N, C * stack, H, W)."""

    def __init__(self, env: VectorEnv, obs: ObsConfig) -> None:
        super().__init__(env)
        self._obs_config = obs
        self.single_observation_space = _stack_space(obs)
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)

    def observations(self, observations: Any) -> Any:
        return _to_channels(np.asarray(observations), self._obs_config)


def preprocess_image_env(env: gym.Env, obs: ObsConfig, frame_skip: int | None = None) -> gym.Env:
    """Make any env with image observations emit ``obs.shape`` uint8: resize, colour, skip, stack.

    ``frame_skip`` defaults to ``obs.frame_skip`` (max over the last two frames, rewards summed).
    """
    from gymnasium.wrappers import MaxAndSkipObservation

    from .preprocess import preprocess_frame

    space = env.observation_space
    if space == _stack_space(obs):
        return env
    is_image = (
        isinstance(space, spaces.Box)
        and space.dtype == np.uint8
        and (space.shape is not None)
        and (len(space.shape) == 2 or (len(space.shape) == 3 and space.shape[2] in (1, 3)))
    )
    if not is_image:
        raise EnvError(
            f"observation space {space} is not an image (uint8 HxW, HxWx1 or HxWx3) nor the model's "
            f"{obs.shape}; wrap the env with gymnasium.wrappers.AddRenderObservation(env, render_only=True)"
        )
    skip = obs.frame_skip if frame_skip is None else frame_skip
    if skip < 1:
        raise EnvError(f"frame_skip={skip} must be >= 1")
    if skip > 1:
        env = MaxAndSkipObservation(env, skip=skip)
    env = TransformObservation(
        env, lambda o: preprocess_frame(np.asarray(o), obs), spaces.Box(0, 255, obs.frame_shape, np.uint8)
    )
    env = FrameStackObservation(env, obs.frame_stack, padding_type="zero")
    return TransformObservation(env, lambda o: _to_channels_hwc(np.asarray(o), obs), _stack_space(obs))


def _to_channels_hwc(stacked: np.ndarray, obs: ObsConfig) -> np.ndarray:
    # (stack, H, W, C) from preprocess_frame, gray included (C = 1).
    return np.ascontiguousarray(np.moveaxis(stacked, -1, -3).reshape(obs.shape))


__all__ = [
    "TEST_MAX_EPISODE_STEPS",
    "TRAIN_MAX_EPISODE_STEPS",
    "AtariGame",
    "EpisodicLife",
    "VectorChannels",
    "is_atari",
    "make_atari_env",
    "make_atari_vector_env",
    "make_env",
    "parse_atari_id",
    "preprocess_image_env",
]


def make_env(
    env_id: str | gym.Env[Any, Any] | VectorEnv,
    *,
    model: Any,
    num_envs: int = 1,
    device: Any = None,
    adapter: Any = None,
    latent_actions: bool = False,
    include_pixels: bool = False,
    allow_sharing: bool = False,
    adapter_every: int = 1000,
    infer_latent_actions: bool = True,
    train: bool = True,
    seed: int | None = None,
    **env_kwargs: Any,
) -> Any:
    """An env that serves a FICC model's latent states, built with the preprocessing the model expects.

    ``model``: a :class:`~ficc_zoo.model.FICCModel`, a checkpoint directory or a registered name /
    ``ORG/REPO[@REV]`` (:func:`ficc_zoo.registry.load`). ``device`` defaults to ``cpu`` for loaded models
    and to the model's own device for an instance. ``adapter``: an
    :class:`~ficc_zoo.adapter.ActionAdapter`, a path to ``adapter.json``, or None for the checkpoint's own
    ``adapter.json`` (a fresh one if it has none).

    Atari ids (``{Game}NoFrameskip-v4``, ``ALE/{Game}-v5``) follow the EfficientZero protocol
    (``train`` picks the training or test variant; ``noop_max``, ``max_episode_steps``, ``render_mode``,
    and for ``num_envs > 1`` ``backend`` and ``num_threads`` are accepted). Other ids are made with
    ``gymnasium.make(env_id, **env_kwargs)`` and their image observations resized, coloured and stacked
    to the model's ``ObsConfig`` (``frame_skip=`` overrides its frame skip). An env instance or a
    ``VectorEnv`` may be passed instead of an id.

    ``infer_latent_actions=False`` skips the LAG (no ``latent_action``, the adapter stops counting) for
    agents that only want latent states.

    Returns a :class:`~ficc_zoo.wrappers.FICCWrapper` for ``num_envs == 1`` (and env instances), else a
    :class:`~ficc_zoo.wrappers.FICCVectorWrapper`.
    """
    from .wrappers import FICCVectorWrapper, FICCWrapper, resolve_model, saved_adapter

    if num_envs < 1:
        raise EnvError(f"num_envs={num_envs} must be >= 1")
    net, saved = resolve_model(model, device)
    saved = game_adapter(saved, env_id)
    if adapter is None and saved is not None:
        adapter = saved_adapter(saved, model)
    obs = net.config.obs
    options: dict[str, Any] = {
        "adapter": adapter,
        "adapter_every": adapter_every,
        "latent_actions": latent_actions,
        "include_pixels": include_pixels,
        "allow_sharing": allow_sharing,
        "infer_latent_actions": infer_latent_actions,
    }
    if isinstance(env_id, VectorEnv):
        return FICCVectorWrapper(env_id, net, **options)
    if isinstance(env_id, gym.Env):
        if num_envs != 1:
            raise EnvError("an env instance is one env; pass an id (or a VectorEnv) for num_envs > 1")
        env = preprocess_image_env(env_id, obs, env_kwargs.pop("frame_skip", None))
        _reject_unused(env_kwargs, "an env instance")
        _seed(env, seed)
        return FICCWrapper(env, net, **options)

    if parse_atari_id(env_id) is not None:
        atari: dict[str, Any] = {
            k: env_kwargs.pop(k) for k in ("noop_max", "max_episode_steps") if k in env_kwargs
        }
        if num_envs == 1:
            atari["render_mode"] = env_kwargs.pop("render_mode", None)
            _reject_unused(env_kwargs, env_id)
            return FICCWrapper(make_atari_env(env_id, obs, train=train, seed=seed, **atari), net, **options)
        atari.update({k: env_kwargs.pop(k) for k in ("backend", "num_threads") if k in env_kwargs})
        _reject_unused(env_kwargs, f"{env_id} with num_envs > 1")
        venv = make_atari_vector_env(env_id, obs, num_envs, train=train, seed=seed, **atari)
        return FICCVectorWrapper(venv, net, **options)

    frame_skip = env_kwargs.pop("frame_skip", None)
    backend = env_kwargs.pop("backend", "sync")

    def make_one() -> gym.Env[Any, Any]:
        try:
            raw = gym.make(env_id, **env_kwargs)
        except gym.error.Error as e:
            raise EnvError(f"gymnasium cannot make {env_id!r} ({e}); check the id and its extras") from None
        return preprocess_image_env(raw, obs, frame_skip)

    if num_envs == 1:
        env = make_one()
        _seed(env, seed)
        return FICCWrapper(env, net, **options)
    if backend not in ("sync", "async"):
        raise EnvError(f"backend={backend!r} for a non-Atari env; use sync or async")
    fns = [make_one] * num_envs
    venv = gym.vector.SyncVectorEnv(fns) if backend == "sync" else gym.vector.AsyncVectorEnv(fns)
    _seed(venv, seed)
    return FICCVectorWrapper(venv, net, **options)


def game_adapter(saved: dict[str, Any] | None, env_id: Any) -> dict[str, Any] | None:
    """The adapter.json content for ``env_id``: multi-game models keep one adapter per game.

    A multi-game checkpoint's adapter.json is ``{"games": {env_id: adapter, ...}}``; Atari ids match by
    game (``BreakoutNoFrameskip-v4`` and ``ALE/Breakout-v5`` share the adapter). A game without one gets
    a fresh adapter (None).
    """
    if saved is None or "games" not in saved:
        return saved
    games = saved["games"] if isinstance(saved["games"], dict) else {}
    if not isinstance(env_id, str):
        return None
    if env_id in games:
        return games[env_id]
    wanted = parse_atari_id(env_id)
    for key, value in games.items():
        other = parse_atari_id(key)
        if wanted is not None and other is not None and other.game == wanted.game:
            return value
    return None


def _seed(env: Any, seed: int | None) -> None:
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)


def _reject_unused(kwargs: dict[str, Any], what: str) -> None:
    if kwargs:
        raise EnvError(f"{what} does not take {', '.join(sorted(kwargs))}; remove them (see make_env's docs)")
