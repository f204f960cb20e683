"""Self-play over a Gymnasium vector env, and evaluation episodes.

One search covers all envs at once. Acting: uniformly random actions during the warm-up, then actions
sampled from the root visit counts at the scheduled temperature, with root Dirichlet noise. Evaluation:
argmax of visits, no noise, separate env copies (``train=False`` protocol).

For exact resume, episodes are never cut by a checkpoint: :meth:`Collector.drain` lets each env finish
its episode and then idle (stepping with random actions whose data is discarded); the checkpoint is
written once every env is idle, and collection restarts with a seeded reset of all envs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from .config import EZConfig
from .mcts import select_action
from .networks import EZNetwork
from .replay import EpisodeWriter, FrameCodec, GameBlock
from .search import initial_inference, run_search

EnvFn = Callable[[], gym.Env]


def temperature(cfg: EZConfig, progress: float) -> float:
    """Visit-count temperature at a training progress in [0, 1] (1, then 0.5 after 50%, 0.25 after 75%)."""
    t = cfg.temperatures[0]
    for milestone, value in zip(cfg.temperature_milestones, cfg.temperatures[1:]):
        if progress >= milestone:
            t = value
    return t


def make_vector_env(env_fns: list[EnvFn]) -> gym.vector.VectorEnv:
    """A synchronous vector env with same-step autoreset (the final observation lands in ``info``)."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    return SyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)


@dataclass
class StepResult:
    blocks: list[GameBlock] = field(default_factory=list)
    transitions: int = 0
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    #: For the FICC adapter: (o_t, a_t, o_{t+1}) of the recorded transitions.
    obs: np.ndarray | None = None
    actions: np.ndarray | None = None
    next_obs: np.ndarray | None = None


def frame_codec(cfg: EZConfig) -> tuple[FrameCodec, int]:
    """How self-play stores frames, and the stack depth of an observation."""
    if cfg.is_vector:
        return FrameCodec((cfg.vector_obs_dim,), "float32", 0), 1
    o = cfg.obs
    return FrameCodec((o.frame_channels, o.height, o.width), "uint8", cfg.compress_level), o.frame_stack


class Collector:
    """Batched self-play: ``num_envs`` envs, one batched search per step, game blocks out."""

    def __init__(self, cfg: EZConfig, env_fns: list[EnvFn], num_actions: int):
        self.cfg = cfg
        self.env = make_vector_env(env_fns)
        self.num_envs = len(env_fns)
        self.num_actions = num_actions
        codec, stack = frame_codec(cfg)
        pad = cfg.unroll_steps + cfg.td_steps
        self.writers = [EpisodeWriter(codec, stack, cfg.block_size, pad) for _ in env_fns]
        self.obs: np.ndarray | None = None
        self.active = np.ones(self.num_envs, dtype=bool)
        self.draining = False
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, seeds: list[int]) -> None:
        obs, _ = self.env.reset(seed=seeds)  # type: ignore[arg-type]  # vector envs take one seed per env
        self.obs = np.asarray(obs)
        for w, o in zip(self.writers, self.obs):
            w.reset(o)
        self.active[:] = True
        self.draining = False
        self._returns[:] = 0
        self._lengths[:] = 0

    def drain(self) -> None:
        """From now on, envs whose episode ends stay idle until the next :meth:`reset`."""
        self.draining = True

    @property
    def idle(self) -> bool:
        return not self.active.any()

    def step(
        self,
        net: EZNetwork,
        rng: np.random.Generator,
        temp: float,
        random_actions: bool,
        limit: int | None = None,
    ) -> StepResult:
        """Act once in every env; ``limit`` caps the transitions recorded (surplus envs go idle)."""
        assert self.obs is not None, "reset first"
        if limit is not None and self.active.sum() > limit:
            extra = np.flatnonzero(self.active)[limit:]
            self.active[extra] = False
        act_idx = np.flatnonzero(self.active)
        actions = rng.integers(0, self.num_actions, size=self.num_envs, dtype=np.int64)
        policies = np.full((self.num_envs, self.num_actions), 1.0 / self.num_actions, dtype=np.float32)
        root_values = np.zeros(self.num_envs, dtype=np.float32)
        if len(act_idx) and not random_actions:
            root = initial_inference(net, self.obs[act_idx])
            result = run_search(net, root, self.cfg, rng)
            actions[act_idx] = select_action(result.visit_counts, temp, rng)
            visits = result.visit_counts.astype(np.float32)
            policies[act_idx] = visits / visits.sum(1, keepdims=True)
            root_values[act_idx] = result.root_values
        next_obs, rewards, terminated, truncated, info = self.env.step(actions)
        next_obs = np.asarray(next_obs)
        done = np.logical_or(terminated, truncated)
        final = next_obs.copy()
        if "final_obs" in info:
            for j in np.flatnonzero(info.get("_final_obs", done)).tolist():
                final[j] = np.asarray(info["final_obs"][j])
        out = StepResult(transitions=len(act_idx))
        for i in act_idx.tolist():
            out.blocks += self.writers[i].step(
                int(actions[i]),
                float(rewards[i]),
                float(root_values[i]),
                policies[i],
                final[i],
                bool(terminated[i]),
                bool(truncated[i]),
            )
            self._returns[i] += float(rewards[i])
            self._lengths[i] += 1
            if done[i]:
                out.episode_returns.append(float(self._returns[i]))
                out.episode_lengths.append(int(self._lengths[i]))
                self._returns[i] = 0
                self._lengths[i] = 0
                if self.draining:
                    self.active[i] = False
                else:
                    self.writers[i].reset(next_obs[i])
        if len(act_idx):
            out.obs = self.obs[act_idx]
            out.actions = actions[act_idx]
            out.next_obs = final[act_idx]
        self.obs = next_obs
        return out

    def close(self) -> None:
        self.env.close()


def evaluate(
    cfg: EZConfig,
    env_fns: list[EnvFn],
    net: EZNetwork,
    episodes: int,
    seed: int,
) -> list[float]:
    """Returns of ``episodes`` evaluation episodes: argmax of visits, no root noise.

    Each env plays a fixed share of the episodes (so short episodes are not over-represented); env i's
    j-th episode starts from seed ``seed + i`` (later episodes continue the env's own RNG).
    """
    n = min(len(env_fns), episodes)
    quota = [episodes // n + (1 if i < episodes % n else 0) for i in range(n)]
    env = make_vector_env(env_fns[:n])
    rng = np.random.default_rng(seed)
    returns: list[float] = []
    try:
        obs, _ = env.reset(seed=[seed + i for i in range(n)])  # type: ignore[arg-type]
        obs = np.asarray(obs)
        running = np.zeros(n)
        done_count = [0] * n
        was_training = net.training
        net.eval()
        while any(done_count[i] < quota[i] for i in range(n)):
            live = np.array([done_count[i] < quota[i] for i in range(n)])
            actions = rng.integers(0, net.num_actions, size=n, dtype=np.int64)
            idx = np.flatnonzero(live)
            root = initial_inference(net, obs[idx])
            result = run_search(net, root, cfg, None)
            actions[idx] = select_action(result.visit_counts, 0.0, rng)
            obs, rewards, terminated, truncated, _ = env.step(actions)
            obs = np.asarray(obs)
            running += rewards
            for i in np.flatnonzero(np.logical_or(terminated, truncated)).tolist():
                if live[i]:
                    returns.append(float(running[i]))
                    done_count[i] += 1
                running[i] = 0
        net.train(was_training)
    finally:
        env.close()
    return returns


@torch.no_grad()
def latent_codes(ficc: torch.nn.Module, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The pretrained LAG's code for transitions (o_t, o_{t+1}), with the pretrained R (both frozen)."""
    s = ficc.encode(torch.from_numpy(obs))  # type: ignore[operator]
    s_next = ficc.encode(torch.from_numpy(next_obs))  # type: ignore[operator]
    return ficc.infer_latent_action(s, s_next).code.cpu().numpy().astype(np.int64)  # type: ignore[operator]


__all__ = [
    "Collector",
    "StepResult",
    "evaluate",
    "frame_codec",
    "latent_codes",
    "make_vector_env",
    "temperature",
]
