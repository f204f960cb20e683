"""Record episodes from a Gymnasium env as lossless videos (``ficc collect``).

ALE games follow the EfficientZero protocol (``shared/spec/efficientzero.md``): no sticky actions,
frame skip 4 with the max over the last two frames (gymnasium's ``AtariPreprocessing`` at the raw
210x160 RGB size, so the video keeps every pixel), up to 30 no-op resets. Other envs are recorded
from ``render()`` at their own step rate.

With ``labels=True`` each episode gets ``episode_XXXX.labels.npz`` (actions, rewards, terminals per
frame; the action at frame i leads to frame i+1 and is -1 on the last frame), for evaluation only.
On ALE games it also writes ``identifiability.json``: for a sample of states, the emulator state is
cloned, every action is applied, and actions giving an identical next frame are grouped; under a
uniform policy no inverse model can beat E[1/|group(a)|] (``shared/spec/evaluation.md``).
"""

from __future__ import annotations

import contextlib
import difflib
import errno
import io
import json
import os
import zipfile
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..config import ObsConfig
from ..errors import DataError, EnvError
from ..io import atomic_dir, atomic_write_json
from ..preprocess import preprocess_frame
from .video import LOSSLESS_SUFFIX, LosslessVideoWriter

COLLECT_FORMAT = "ficc-collect"
IDENTIFIABILITY_FILE = "identifiability.json"
#: The ALE runs at 60 frames per second; with frame skip 4 the agent acts 15 times a second.
ALE_FPS = 60
ALE_FRAME_SKIP = 4
#: Test-time episode cap of the Atari protocol: 27,000 agent steps = 108,000 frames.
ALE_MAX_EPISODE_STEPS = 27_000


@dataclass
class CollectEnv:
    """A created env and what the recorder needs to know about it."""

    env: Any
    is_ale: bool
    fps: float
    frame_skip: int
    num_actions: int | None
    action_meanings: list[str] | None

    def frame(self, obs: Any) -> np.ndarray:
        # AtariPreprocessing at the raw size returns the max-pooled RGB screen itself.
        if self.is_ale:
            return np.asarray(obs, dtype=np.uint8)
        import gymnasium as gym

        try:
            frame = self.env.render()
        except gym.error.Error as e:
            raise EnvError(f"cannot render {self.env.spec.id if self.env.spec else self.env}: {e}") from None
        if not isinstance(frame, np.ndarray) or frame.ndim != 3:
            raise EnvError(f"{self.env} does not render rgb_array frames; ficc collect records pixels")
        return np.asarray(frame, dtype=np.uint8)


def make_env(env_id: str, noop_max: int = 30) -> CollectEnv:
    """Create ``env_id`` for recording; an unknown id is an EnvError that suggests close names."""
    import gymnasium as gym

    try:
        import ale_py

        gym.register_envs(ale_py)
    except ImportError:  # pragma: no cover - ale-py is a dependency, but non-Atari envs work without it
        pass
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        hint = (
            f"did you mean {', '.join(close)}?" if close else "e.g. ALE/Breakout-v5 or BreakoutNoFrameskip-v4"
        )
        raise EnvError(f"unknown environment id {env_id!r}; {hint}") from None
    is_ale = "ale_py" in str(spec.entry_point)
    try:
        if is_ale:
            from gymnasium.wrappers import AtariPreprocessing

            base: Any = gym.make(env_id, frameskip=1, repeat_action_probability=0.0).unwrapped
            h, w = base.observation_space.shape[:2]
            env: Any = AtariPreprocessing(
                base, noop_max=noop_max, frame_skip=ALE_FRAME_SKIP, screen_size=(w, h), grayscale_obs=False
            )
            meanings = list(base.get_action_meanings())
            return CollectEnv(env, True, ALE_FPS / ALE_FRAME_SKIP, ALE_FRAME_SKIP, len(meanings), meanings)
        env = gym.make(env_id, render_mode="rgb_array")
    except gym.error.Error as e:
        raise EnvError(f"cannot create {env_id!r}: {e}") from None
    n = int(env.action_space.n) if isinstance(env.action_space, gym.spaces.Discrete) else None
    fps = float(env.metadata.get("render_fps") or 30)
    return CollectEnv(env, False, fps, 1, n, None)


# -- policies --------------------------------------------------------------------------------------

Policy = Callable[[np.ndarray, Any], Any]


def make_policy(spec: str, cenv: CollectEnv, seed: int) -> tuple[Policy, Callable[[], None]]:
    """(act(frame, obs) -> action, reset()) for ``random``, ``epsilon:EPS[:SB3_PATH]`` or ``sb3:PATH``.

    ``epsilon:EPS`` repeats the previous action and picks a uniform one with probability EPS (players
    hold buttons, so this gives more natural footage than i.i.d. actions); with a model path the greedy
    action comes from that Stable-Baselines3 model instead.
    """
    space = cenv.env.action_space
    space.seed(seed)
    rng = np.random.default_rng(seed)
    if spec == "random":
        return (lambda frame, obs: space.sample()), (lambda: None)
    if spec.startswith("sb3:"):
        model = _SB3Policy(spec[4:], cenv)
        return model, model.reset
    if spec.startswith("epsilon:"):
        eps_text, _, path = spec[len("epsilon:") :].partition(":")
        try:
            eps = float(eps_text)
        except ValueError:
            eps = -1.0
        if not 0.0 <= eps <= 1.0:
            raise EnvError(f"--policy {spec}: epsilon must be a number in [0, 1], e.g. epsilon:0.25")
        greedy = _SB3Policy(path.removeprefix("sb3:"), cenv) if path else None
        last: list[Any] = [space.sample()]

        def act(frame: np.ndarray, obs: Any) -> Any:
            if greedy is not None:
                proposal = greedy(frame, obs)
                last[0] = space.sample() if rng.random() < eps else proposal
            elif rng.random() < eps:
                last[0] = space.sample()
            return last[0]

        def reset() -> None:
            if greedy is not None:
                greedy.reset()

        return act, reset
    raise EnvError(f"--policy {spec!r}; use random, epsilon:EPS, epsilon:EPS:MODEL.zip or sb3:MODEL.zip")


class _SB3Policy:
    """A saved Stable-Baselines3 model acting from our frames, rebuilt into its own observation format."""

    def __init__(self, path: str, cenv: CollectEnv) -> None:
        import stable_baselines3 as sb3

        p = Path(path).expanduser()
        if not p.is_file():
            raise EnvError(f"SB3 model {p} does not exist; pass the .zip written by model.save()")
        algo = _sb3_algorithm(p)
        cls = getattr(sb3, algo)
        try:
            self.model = cls.load(str(p), device="cpu")
        except Exception as e:  # SB3 raises many types for a bad zip
            raise EnvError(f"cannot load SB3 model {p} as {algo}: {e}") from None
        space = self.model.observation_space
        self.image = len(space.shape or ()) == 3 and space.dtype == np.uint8
        self.frames: deque[np.ndarray] = deque()
        if self.image:
            shape = tuple(space.shape)
            self.channel_first = shape[0] < shape[-1]
            c, h, w = shape if self.channel_first else (shape[2], shape[0], shape[1])
            gray = c % 3 != 0 or c == 0
            per = 1 if gray else 3
            self.stack = c // per
            self.obs_cfg = ObsConfig(height=h, width=w, grayscale=gray, frame_stack=self.stack)

    def reset(self) -> None:
        self.frames.clear()

    def __call__(self, frame: np.ndarray, obs: Any) -> Any:
        if not self.image:
            action, _ = self.model.predict(obs, deterministic=True)
            return _scalar(action)
        f = preprocess_frame(frame, self.obs_cfg)
        if not self.frames:
            self.frames.extend([f] * self.stack)
        self.frames.append(f)
        while len(self.frames) > self.stack:
            self.frames.popleft()
        x = np.concatenate(list(self.frames), axis=2)
        if self.channel_first:
            x = x.transpose(2, 0, 1)
        action, _ = self.model.predict(x, deterministic=True)
        return _scalar(action)


def _scalar(action: Any) -> Any:
    arr = np.asarray(action)
    return int(arr.reshape(-1)[0]) if arr.dtype.kind in "iu" and arr.size == 1 else arr


def _sb3_algorithm(path: Path) -> str:
    """PPO / A2C / DQN from the policy class recorded in the zip's ``data`` JSON."""
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise EnvError(
            f"{path} is not a Stable-Baselines3 model zip ({e}); pass the file model.save() wrote"
        ) from None
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for name in ("dqn", "a2c", "sac", "td3", "ddpg"):
        if f".{name}." in module:
            return name.upper()
    return "PPO"  # ActorCriticPolicy: PPO and A2C share it, and predict() is the same for both.


# -- identifiability -------------------------------------------------------------------------------


def probe_action_effects(env: Any, num_actions: int) -> list[np.ndarray]:
    """The next frame of every action from the current state, leaving the env exactly as it was.

    Runs ``AtariPreprocessing.step`` itself (the same frame skip and max-pool as the recording) from a
    cloned emulator state, with the wrapper's pooling buffers restored before each action.
    """
    ale = env.unwrapped.ale
    state = ale.cloneState()
    buffers = [b.copy() for b in env.obs_buffer]
    game_over, lives = env.game_over, env.lives
    frames = []
    try:
        for a in range(num_actions):
            ale.restoreState(state)
            for b, saved in zip(env.obs_buffer, buffers):
                b[...] = saved
            obs, *_ = env.step(a)
            frames.append(np.array(obs, copy=True))
    finally:
        ale.restoreState(state)
        for b, saved in zip(env.obs_buffer, buffers):
            b[...] = saved
        env.game_over, env.lives = game_over, lives
    return frames


def effect_groups(frames: list[np.ndarray]) -> list[list[int]]:
    """Actions grouped by identical next frame, each group sorted, groups by their first action."""
    groups: dict[bytes, list[int]] = {}
    for a, f in enumerate(frames):
        groups.setdefault(f.tobytes(), []).append(a)
    return sorted(groups.values())


def identifiability_ceiling(samples: list[list[list[int]]], num_actions: int) -> float:
    """E[1/|group(a)|] under a uniform action: the mean of (number of groups) / A over the states."""
    if not samples:
        return float("nan")
    return float(np.mean([len(groups) / num_actions for groups in samples]))


# -- recording -------------------------------------------------------------------------------------


def collect(
    env_id: str,
    steps: int,
    out_dir: str | os.PathLike[str],
    *,
    policy: str = "random",
    seed: int = 0,
    labels: bool = False,
    identifiability_samples: int = 200,
    max_episode_steps: int | None = None,
    noop_max: int = 30,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Record ``steps`` agent steps of ``env_id`` into ``out_dir``; returns the ``collect.json`` record.

    The folder is written atomically (a failure leaves nothing) and can be given to ``ficc ingest``,
    :func:`ficc_zoo.data.ingest` or :func:`ficc_zoo.data.open_dataset` as it is.
    """
    if steps < 1:
        raise DataError(f"--steps {steps} must be >= 1")
    out = Path(out_dir).expanduser()
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise DataError(f"{out} already exists and is not empty; choose another --out or pass --overwrite")
    cenv = make_env(env_id, noop_max=noop_max)
    if labels and cenv.num_actions is None:
        raise EnvError(
            f"{env_id} has a {cenv.env.action_space} action space; --labels needs discrete actions"
        )
    uses_model = policy.startswith("sb3:") or policy.count(":") >= 2
    with _torch_threads(1) if uses_model else contextlib.nullcontext():
        return _record(
            cenv,
            env_id,
            steps,
            out,
            policy,
            seed,
            labels,
            identifiability_samples,
            max_episode_steps,
            noop_max,
        )


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    # Batch-1 policy inference gains nothing from threads, and on a busy machine their synchronisation
    # makes each step tens of times slower; the caller's setting is restored afterwards.
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _record(
    cenv: CollectEnv,
    env_id: str,
    steps: int,
    out: Path,
    policy: str,
    seed: int,
    labels: bool,
    identifiability_samples: int,
    max_episode_steps: int | None,
    noop_max: int,
) -> dict[str, Any]:
    act, reset_policy = make_policy(policy, cenv, seed)
    cap = max_episode_steps or (ALE_MAX_EPISODE_STEPS if cenv.is_ale else None)
    probe = labels and cenv.is_ale and identifiability_samples > 0
    probe_at = (
        set(
            np.random.default_rng([seed, 1])
            .choice(steps, size=min(steps, identifiability_samples), replace=False)
            .tolist()
        )
        if probe
        else set()
    )
    samples: list[dict[str, Any]] = []
    episodes: list[dict[str, Any]] = []
    try:
        with atomic_dir(out) as tmp:
            total = 0
            obs, _ = cenv.env.reset(seed=seed)
            while total < steps:
                k = len(episodes)
                name = f"episode_{k:04d}"
                writer = LosslessVideoWriter(tmp / f"{name}{LOSSLESS_SUFFIX}", cenv.fps)
                reset_policy()
                frame = cenv.frame(obs)
                writer.write(frame)
                actions: list[int] = []
                rewards: list[float] = []
                ret, t, terminated, truncated = 0.0, 0, False, False
                try:
                    while total < steps:
                        if total in probe_at:
                            groups = effect_groups(probe_action_effects(cenv.env, int(cenv.num_actions or 0)))
                            samples.append({"episode": k, "t": t, "groups": groups})
                        action = act(frame, obs)
                        obs, reward, terminated, truncated, _ = cenv.env.step(action)
                        frame = cenv.frame(obs)
                        writer.write(frame)
                        actions.append(int(action) if cenv.num_actions is not None else -1)
                        rewards.append(float(reward))
                        ret += float(reward)
                        t += 1
                        total += 1
                        if terminated or truncated or (cap is not None and t >= cap):
                            break
                except BaseException:
                    writer.abort()
                    raise
                n = writer.close()
                record: dict[str, Any] = {
                    "file": f"{name}{LOSSLESS_SUFFIX}",
                    "frames": n,
                    "steps": t,
                    "return": ret,
                    "terminated": bool(terminated),
                    "truncated": bool(not terminated),
                    "labels": None,
                }
                if labels:
                    record["labels"] = f"{name}.labels.npz"
                    _write_labels(tmp / record["labels"], actions, rewards, bool(terminated))
                episodes.append(record)
                if total < steps:
                    obs, _ = cenv.env.reset()
            meta = {
                "format": COLLECT_FORMAT,
                "format_version": 1,
                "ficc_zoo_version": __version__,
                "env_id": env_id,
                "seed": seed,
                "policy": policy,
                "steps": total,
                "frames": sum(ep["frames"] for ep in episodes),
                "fps": cenv.fps,
                "frame_skip": cenv.frame_skip,
                "max_pool": cenv.is_ale,
                "sticky_actions": 0.0 if cenv.is_ale else None,
                "noop_max": noop_max if cenv.is_ale else None,
                "max_episode_steps": cap,
                "frame_shape": list(frame.shape),
                "num_actions": cenv.num_actions,
                "action_meanings": cenv.action_meanings,
                "labels": labels,
                "identifiability": IDENTIFIABILITY_FILE if probe else None,
                "episodes": episodes,
            }
            if probe:
                num_actions = int(cenv.num_actions or 0)
                atomic_write_json(
                    tmp / IDENTIFIABILITY_FILE,
                    {
                        "env_id": env_id,
                        "num_actions": num_actions,
                        "ceiling": identifiability_ceiling([s["groups"] for s in samples], num_actions),
                        "samples": samples,
                    },
                )
            atomic_write_json(tmp / "collect.json", meta)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DataError(
                f"disk full while recording into {out}; nothing was kept: free space and retry"
            ) from None
        raise
    finally:
        cenv.env.close()
    return meta


def _write_labels(path: Path, actions: list[int], rewards: list[float], terminated: bool) -> None:
    n = len(actions) + 1
    acts = np.full(n, -1, dtype=np.int64)
    acts[:-1] = actions
    rews = np.zeros(n, dtype=np.float32)
    rews[:-1] = rewards
    terms = np.zeros(n, dtype=bool)
    terms[-1] = terminated
    buf = io.BytesIO()
    np.savez(buf, actions=acts, rewards=rews, terminals=terms)
    path.write_bytes(buf.getvalue())
