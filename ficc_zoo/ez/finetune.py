"""``ficc finetune``: EfficientZero on one game, from scratch or from a pretrained FICC model.

Run directory::

    RUN_DIR/run.json          what was asked (env, model, preset, seed) and the full EZConfig
    RUN_DIR/metrics.jsonl     one record per log interval / episode batch / evaluation (step = env steps)
    RUN_DIR/tb/               the same scalars for TensorBoard
    RUN_DIR/checkpoint/       learner.safetensors, replay.npz, state.json: everything to resume exactly
    RUN_DIR/adapters/GAME.json  FICC only: this game's action adapter (counts + map)
    RUN_DIR/agent/            the final agent: config.json + model.safetensors (+ adapter.json)
    RUN_DIR/results.json      evaluation returns and human-normalised scores

Everything is written atomically. Collection and learning interleave in one process, paced by counters
(``learner_steps`` spread evenly over the env steps after the warm-up), so a run is a deterministic
function of its seed on a given machine; ``--resume`` continues from the last checkpoint and gives the
same result as a run that was never interrupted.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import CheckpointError, ConfigError, EnvError
from ..io import atomic_dir, atomic_write_json, remove_stale_temps
from ..signals import StopRequest
from .config import EZConfig
from .hns import game_name, human_normalized_score
from .learner import Learner
from .networks import EZNetwork
from .reanalyze import Batch, make_batch
from .replay import ReplayBuffer
from .selfplay import Collector, EnvFn, evaluate, frame_codec, latent_codes, temperature

RUN_FORMAT = 1
AGENT_MODEL_TYPE = "ficc-efficientzero"


# -- environments ---------------------------------------------------------------------------------
def make_env_fns(env_id: str, cfg: EZConfig, train: bool, count: int) -> list[EnvFn]:
    """Env constructors: the Atari protocol for image configs, ``gym.make`` for vector ones."""
    steps = cfg.max_episode_steps if train else cfg.eval_max_episode_steps
    if cfg.is_vector:
        import gymnasium as gym

        return [lambda: gym.make(env_id, max_episode_steps=steps) for _ in range(count)]
    from ..envs import make_atari_env

    return [
        lambda: make_atari_env(env_id, cfg.obs, train=train, max_episode_steps=steps) for _ in range(count)
    ]


def probe_env(env_id: str, cfg: EZConfig) -> tuple[int, tuple[int, ...]]:
    """(number of actions, observation shape) of an env, checked against the config."""
    import gymnasium as gym

    try:
        env = make_env_fns(env_id, cfg, True, 1)[0]()
    except gym.error.Error as e:
        raise EnvError(
            f"cannot make {env_id!r} ({e}); check the env id (e.g. BreakoutNoFrameskip-v4)"
        ) from None
    try:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise EnvError(
                f"{env_id} has a {type(env.action_space).__name__} action space; EfficientZero needs Discrete"
            )
        shape = tuple(env.observation_space.shape or ())
        return int(env.action_space.n), shape
    finally:
        env.close()


# -- agents -----------------------------------------------------------------------------------------
def save_agent(net: EZNetwork, directory: Path, env_id: str, adapter: dict[str, Any] | None) -> Path:
    """Write the final agent as config.json + model.safetensors (+ adapter.json), atomically."""
    from safetensors.torch import save_file

    from .. import __version__

    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    meta = {
        "model_type": AGENT_MODEL_TYPE,
        "ficc_zoo_version": __version__,
        "env_id": env_id,
        "num_actions": net.num_actions,
        "num_codes": int(net.action_codebook.shape[0]) if net.latent_actions else 0,
        "code_dim": int(net.action_codebook.shape[1]) if net.latent_actions else 0,
        "config": net.config.to_dict(),
    }
    with atomic_dir(directory) as tmp:
        (tmp / "config.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        save_file(
            state, str(tmp / "model.safetensors"), metadata={"format": "pt", "model_type": AGENT_MODEL_TYPE}
        )
        if adapter is not None:
            (tmp / "adapter.json").write_text(json.dumps(adapter, indent=2) + "\n")
    return directory


def load_agent(directory: str | Path, device: str | torch.device = "cpu") -> EZNetwork:
    """Load an agent written by :func:`save_agent` (safetensors + JSON, nothing unpickled)."""
    from safetensors.torch import load_file

    directory = Path(directory)
    cfg_path = directory / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(
            f"{directory} has no config.json; pass RUN_DIR/agent of a finished `ficc finetune`"
        )
    try:
        meta = json.loads(cfg_path.read_text())
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("model_type") != AGENT_MODEL_TYPE:
        raise CheckpointError(
            f"{cfg_path} is not an EfficientZero agent (model_type != {AGENT_MODEL_TYPE!r}); pass RUN_DIR/agent "
            "of a finished `ficc finetune`"
        )
    from safetensors import SafetensorError

    weights = directory / "model.safetensors"
    try:
        cfg = EZConfig.from_dict(meta["config"])
        net = EZNetwork(cfg, int(meta["num_actions"]), int(meta["num_codes"]), int(meta["code_dim"]))
        net.load_state_dict(load_file(str(weights)))
    except (KeyError, TypeError, ValueError, OSError, RuntimeError, SafetensorError) as e:
        raise CheckpointError(
            f"{directory} is a damaged agent ({e.__class__.__name__} reading {weights.name}); restore the "
            "folder or run `ficc finetune` again"
        ) from None
    return net.to(device).eval()


# -- the run ----------------------------------------------------------------------------------------
def _resolve_ficc(model: Any, device: str) -> tuple[Any, str | None]:
    """(FICCModel or None, a description for run.json)."""
    if model is None or (isinstance(model, str) and model.lower() == "none"):
        return None, None
    from ..model import FICCModel

    if isinstance(model, FICCModel):
        source = getattr(model, "source", None)
        return model.to(device).eval(), str(source) if source else "<in-memory>"
    from ..registry import load

    ficc = load(str(model), device=device)
    return ficc.eval(), str(model)


def build_config(
    preset: str | EZConfig, ficc_config: Any, env_steps: int | None, overrides: dict[str, Any] | None
) -> EZConfig:
    """The run's EZConfig: a preset on the FICC model's network, ``--env-steps`` rescaling the schedule."""
    cfg = preset if isinstance(preset, EZConfig) else EZConfig.preset(preset, ficc=ficc_config)
    if ficc_config is not None:
        from .config import network_from_ficc

        if cfg.is_vector:
            raise ConfigError(
                "a FICC model needs an image preset (tiny, atari50k, atari100k), not the vector one"
            )

        cfg = cfg.with_overrides(**network_from_ficc(ficc_config), lr_schedule="constant")
    if env_steps is not None:
        if env_steps < 2:
            raise ConfigError(f"--env-steps {env_steps} is too small; use at least 2")
        scale = env_steps / cfg.env_steps
        random_steps = min(cfg.random_steps, env_steps // 5)
        cfg = cfg.with_overrides(
            env_steps=env_steps,
            learner_steps=max(1, round(cfg.learner_steps * scale)),
            random_steps=random_steps,
        )
    if overrides:
        cfg = cfg.with_overrides(**overrides)
    return cfg


def _change_budget(cfg: EZConfig, env_steps: int) -> EZConfig:
    """``--env-steps`` on ``--resume``: a longer or shorter run, learner steps rescaled to keep the ratio.

    Everything else stays (warm-up, schedules that refer to fractions of the learner steps follow the new
    total from here on); a budget at or below the steps already taken ends the run at its checkpoint.
    """
    if env_steps <= cfg.random_steps:
        raise ConfigError(
            f"--env-steps {env_steps} on --resume must exceed the run's random warm-up ({cfg.random_steps} steps)"
        )
    learner_steps = max(1, round(cfg.learner_steps * env_steps / cfg.env_steps))
    return cfg.with_overrides(env_steps=env_steps, learner_steps=learner_steps)


def learner_target(cfg: EZConfig, env_steps: int) -> int:
    """Learner steps due after ``env_steps`` transitions (none during the random warm-up)."""
    if env_steps <= cfg.random_steps:
        return 0
    frac = (env_steps - cfg.random_steps) / (cfg.env_steps - cfg.random_steps)
    return min(cfg.learner_steps, math.floor(frac * cfg.learner_steps + 1e-9))


def _summary(env_id: str, env_step: int, learner_step: int, returns: list[float]) -> dict[str, Any]:
    mean = float(np.mean(returns)) if returns else float("nan")
    game = game_name(env_id)
    return {
        "env_step": env_step,
        "learner_step": learner_step,
        "episodes": len(returns),
        "mean_return": mean,
        "std_return": float(np.std(returns)) if returns else float("nan"),
        "returns": returns,
        "hns": human_normalized_score(env_id, mean) if game is not None and returns else None,
    }


class Run:
    """One fine-tuning run, shared by both backends: config, learner, replay, adapter, counters and logs.

    A backend only decides who collects and who computes targets (this process, or Ray actors); what is
    stored, evaluated, checkpointed and reported is defined here once.
    """

    def __init__(
        self,
        env_id: str,
        out: str | Path,
        model: Any = None,
        preset: str | EZConfig = "atari50k",
        *,
        env_steps: int | None = None,
        device: str = "cpu",
        resume: bool = False,
        seed: int = 0,
        overrides: dict[str, Any] | None = None,
        backend: str = "local",
    ):
        run_dir = Path(out)
        run_file = run_dir / "run.json"
        if resume:
            if not run_file.is_file():
                raise CheckpointError(f"{run_dir} has no run.json to resume; start it without --resume")
            try:
                run_info = json.loads(run_file.read_text())
            except (OSError, ValueError):
                run_info = None
            if not isinstance(run_info, dict) or not {"env_id", "config", "seed"} <= set(run_info):
                raise ConfigError(
                    f"{run_file} was not written by ficc finetune; point --out at a finetune run or drop --resume"
                )
            if run_info.get("env_id") != env_id:
                raise ConfigError(
                    f"{run_dir} trains {run_info.get('env_id')}, not {env_id}; resume with the same ENV_ID"
                )
            started_with = run_info.get("backend", "local")
            if started_with != backend:
                raise ConfigError(
                    f"{run_dir} was started with --backend {started_with}; resume it with --backend {started_with}"
                )
            try:
                cfg = EZConfig.from_dict(run_info["config"])
            except ConfigError as e:
                raise ConfigError(f"{run_file}: {e}") from None
            seed = int(run_info["seed"])
            if env_steps is not None and env_steps != cfg.env_steps:
                cfg = _change_budget(cfg, env_steps)
                changes = [*run_info.get("budget_changes", []), {"env_steps": env_steps}]
                atomic_write_json(run_file, {**run_info, "config": cfg.to_dict(), "budget_changes": changes})
            if model is None and run_info.get("model") is not None:
                model = run_info["model"]
            ficc, model_desc = _resolve_ficc(model, device)
            if (model_desc is None) != (run_info.get("model") is None):
                raise ConfigError(
                    f"{run_dir} was started with --model {run_info.get('model') or 'none'}; resume with it"
                )
        else:
            if run_file.exists():
                raise ConfigError(
                    f"{run_dir} already holds a run; pass --resume to continue it or choose another --out"
                )
            ficc, model_desc = _resolve_ficc(model, device)
            cfg = build_config(preset, ficc.config if ficc is not None else None, env_steps, overrides)
        num_actions, obs_shape = probe_env(env_id, cfg)
        if cfg.is_vector and obs_shape != (cfg.vector_obs_dim,):
            if len(obs_shape) != 1:
                raise EnvError(f"{env_id} has observations {obs_shape}; the vector preset needs flat ones")
            cfg = cfg.with_overrides(vector_obs_dim=int(obs_shape[0]))
        if not cfg.is_vector and obs_shape != cfg.obs.shape:
            raise EnvError(f"{env_id} gives observations {obs_shape}, the network expects {cfg.obs.shape}")
        if not resume:
            atomic_write_json(
                run_file,
                {
                    "format": RUN_FORMAT,
                    "env_id": env_id,
                    "model": model_desc,
                    "preset": preset if isinstance(preset, str) else "custom",
                    "seed": seed,
                    "backend": backend,
                    "config": cfg.to_dict(),
                },
            )
        self.run_dir, self.env_id, self.cfg, self.seed = run_dir, env_id, cfg, seed
        self.ficc, self.model_desc, self.num_actions = ficc, model_desc, num_actions

        torch.manual_seed(seed)
        self.adapter: Any = None
        if ficc is not None:
            from ..adapter import ActionAdapter

            fc = ficc.config
            net = EZNetwork(cfg, num_actions, fc.num_codes, fc.code_dim)
            net.load_ficc({k: v.detach().cpu() for k, v in ficc.state_dict().items()})
            pretrained = set(net.pretrained_parameter_names())
            self.adapter = ActionAdapter(num_actions, fc.num_codes, allow_sharing=num_actions > fc.num_codes)
            net.set_action_map(self.adapter.build())
        else:
            net = EZNetwork(cfg, num_actions)
            pretrained = set()
        self.learner = Learner(cfg, net, pretrained, device=device, seed=seed)
        codec, stack = frame_codec(cfg)
        self.buffer = ReplayBuffer(codec, stack, cfg.replay_capacity, cfg.priority_alpha, cfg.priority_eps)
        #: Transitions in replay (a backend whose replay lives elsewhere replaces it).
        self.replay_len: Callable[[], int] = lambda: len(self.buffer)
        self.rng = np.random.default_rng(seed)
        self.state: dict[str, Any] = {
            "env_steps": 0,
            "episodes": 0,
            "evaluations": [],
            "since_adapter": 0,
            "next_eval": cfg.eval_interval or None,
            "next_checkpoint": cfg.checkpoint_interval or None,
            "finished": False,
        }
        self.ckpt = run_dir / "checkpoint"
        if resume:
            # What a kill during a checkpoint write left behind (hidden temp copies).
            remove_stale_temps(run_dir)
        self.resumed = resume and (self.ckpt / "state.json").is_file()
        if self.resumed:
            self._load_checkpoint()
            if self.state["finished"] and self.state["env_steps"] < cfg.env_steps:
                # A finished run given a larger --env-steps goes on; its old final evaluation stays in the
                # history under another tag, so that results.json's "final" is the new budget's.
                self.state["finished"] = False
                for evaluation in self.state["evaluations"]:
                    if evaluation["tag"] == "final":
                        evaluation["tag"] = "extended"

        from ..logging_utils import MetricsLogger

        self.logger = MetricsLogger(run_dir, start_step=self.state["env_steps"] if self.resumed else 0)
        self.game = game_name(env_id) or env_id.replace("/", "_")
        self.eval_fns = make_env_fns(env_id, cfg, False, min(cfg.eval_envs, cfg.eval_episodes))
        self.recent: deque[float] = deque(maxlen=20)
        self._sums: dict[str, float] = {}
        self._count = 0
        self.t_start = time.perf_counter()
        self._env_t0, self._learn_t0 = self.state["env_steps"], self.learner.step

    # -- checkpoints --------------------------------------------------------------------------------
    def _load_checkpoint(self) -> None:
        import zipfile

        from safetensors import SafetensorError
        from safetensors.torch import load_file

        ckpt = self.ckpt
        try:
            saved = json.loads((ckpt / "state.json").read_text())
            self.learner.load_state(load_file(str(ckpt / "learner.safetensors")), saved["learner"])
            self.buffer.load(ckpt / "replay.npz")
            self.rng.bit_generator.state = saved["rng"]
            torch.set_rng_state(load_file(str(ckpt / "torch_rng.safetensors"))["state"])
        except (
            OSError,
            ValueError,
            KeyError,
            TypeError,
            RuntimeError,
            SafetensorError,
            zipfile.BadZipFile,
        ) as e:
            raise CheckpointError(
                f"{ckpt} is damaged ({e.__class__.__name__}); restore it from a backup, or delete it to "
                "restart the run from step 0 with --resume"
            ) from None
        self.state = saved["run"]
        if self.adapter is not None and saved.get("adapter") is not None:
            from ..adapter import ActionAdapter

            self.adapter = ActionAdapter.from_dict(saved["adapter"])
            self.learner.set_action_map(self.adapter.mapping)

    def save_checkpoint(self, save_replay: Callable[[Path], None] | None = None) -> None:
        """Learner, replay (``save_replay`` writes it where the replay lives), RNGs and counters, atomically."""
        from safetensors.torch import save_file

        tensors, learner_meta = self.learner.state()
        with atomic_dir(self.ckpt) as tmp:
            save_file(tensors, str(tmp / "learner.safetensors"))
            save_file({"state": torch.get_rng_state()}, str(tmp / "torch_rng.safetensors"))
            (save_replay or self.buffer.save)(tmp / "replay.npz")
            saved = {
                "learner": learner_meta,
                "rng": self.rng.bit_generator.state,
                "run": self.state,
                "adapter": self.adapter.to_dict() if self.adapter is not None else None,
            }
            (tmp / "state.json").write_text(json.dumps(saved) + "\n")
        if self.adapter is not None:
            self.adapter.save(self.run_dir / "adapters" / f"{self.game}.json")

    # -- bookkeeping shared by the backends ---------------------------------------------------------
    def beta(self) -> float:
        """PER importance exponent, annealed from ``priority_beta`` to 1 over the learner steps."""
        cfg = self.cfg
        return cfg.priority_beta + (1.0 - cfg.priority_beta) * self.learner.step / cfg.learner_steps

    def temperature(self) -> float:
        return temperature(self.cfg, self.learner.step / self.cfg.learner_steps)

    def log_episodes(self, returns: list[float], lengths: list[int]) -> None:
        if not returns:
            return
        self.state["episodes"] += len(returns)
        self.recent.extend(returns)
        self.logger.log(
            self.state["env_steps"],
            {
                "selfplay/return": float(np.mean(returns)),
                "selfplay/length": float(np.mean(lengths)),
                "selfplay/episodes": self.state["episodes"],
            },
        )

    def update_adapter(self, actions: np.ndarray, codes: np.ndarray) -> None:
        """Count (real action, latent code) pairs; rebuild the map every ``adapter_interval`` transitions."""
        assert self.adapter is not None
        self.adapter.update(actions, codes)
        self.state["since_adapter"] += len(actions)
        if self.state["since_adapter"] >= self.cfg.adapter_interval:
            self.learner.set_action_map(self.adapter.build())
            self.state["since_adapter"] = 0
            self.logger.log(self.state["env_steps"], self.adapter.stats())

    def train(self, batch: Batch) -> np.ndarray:
        """One learner step on a batch; logs every ``log_interval`` steps; returns the new priorities."""
        priorities, metrics = self.learner.train_step(batch)
        for key, value in metrics.items():
            self._sums[key] = self._sums.get(key, 0.0) + value
        self._count += 1
        if self.learner.step % self.cfg.log_interval == 0:
            elapsed = max(time.perf_counter() - self.t_start, 1e-9)
            record = {k: v / self._count for k, v in self._sums.items()}
            record.update(
                {
                    "learner_step": self.learner.step,
                    "replay/transitions": self.replay_len(),
                    "speed/env_steps_per_s": (self.state["env_steps"] - self._env_t0) / elapsed,
                    "speed/learner_steps_per_s": (self.learner.step - self._learn_t0) / elapsed,
                }
            )
            self.logger.log(self.state["env_steps"], record)
            self._sums, self._count = {}, 0
        return priorities

    def eval_due(self) -> bool:
        st = self.state
        return st["next_eval"] is not None and self.cfg.env_steps > st["env_steps"] >= st["next_eval"]

    def evaluate(self, tag: str) -> dict[str, Any]:
        """Evaluation episodes with the online network (argmax of visits, no noise), logged and stored."""
        state = self.state
        index = len(state["evaluations"])
        returns = evaluate(
            self.cfg,
            self.eval_fns,
            self.learner.net,
            self.cfg.eval_episodes,
            seed=self.seed * 7919 + 100_003 * (index + 1),
        )
        summary = _summary(self.env_id, state["env_steps"], self.learner.step, returns)
        state["evaluations"].append({**summary, "tag": tag})
        if tag == "periodic":
            state["next_eval"] += self.cfg.eval_interval
        self.logger.log(
            state["env_steps"], {"eval/mean_return": summary["mean_return"], "eval/hns": summary["hns"]}
        )
        return summary

    def finish(self, save_replay: Callable[[Path], None] | None = None, **extra: Any) -> dict[str, Any]:
        """Final evaluation and checkpoint (once), the agent, and ``results.json``."""
        state = self.state
        if not state["finished"]:
            final = self.evaluate("final")
            state["finished"] = True
            self.save_checkpoint(save_replay)
        else:
            final = next(e for e in reversed(state["evaluations"]) if e["tag"] == "final")
        adapter = self.adapter
        save_agent(
            self.learner.net, self.run_dir / "agent", self.env_id, adapter.to_dict() if adapter else None
        )
        results = {
            "env_id": self.env_id,
            "game": game_name(self.env_id),
            "model": self.model_desc,
            "seed": self.seed,
            "env_steps": state["env_steps"],
            "learner_steps": self.learner.step,
            "episodes": state["episodes"],
            "final": final,
            "evaluations": state["evaluations"],
            "adapter": {"game": self.game, "mapping": adapter.mapping, **adapter.stats()}
            if adapter is not None
            else None,
            "agent": "agent",
            "wall_time_s_this_session": time.perf_counter() - self.t_start,
            **extra,
        }
        atomic_write_json(self.run_dir / "results.json", results)
        return results

    def close(self) -> None:
        self.logger.close()


def finetune(
    env_id: str,
    out: str | Path,
    model: Any = None,
    preset: str | EZConfig = "atari50k",
    *,
    env_steps: int | None = None,
    device: str = "cpu",
    resume: bool = False,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    stop_at_env_step: int | None = None,
    backend: str = "local",
    ray_options: Any = None,
) -> dict[str, Any] | None:
    """Train EfficientZero on ``env_id``; returns the content of ``results.json``.

    ``model``: None / ``"none"`` for scratch, a FICC model name, checkpoint path or :class:`FICCModel`.
    ``backend``: ``"local"`` (one process, deterministic) or ``"ray"`` (actors, see
    :mod:`ficc_zoo.ez.ray_backend`; ``ray_options`` is a :class:`~ficc_zoo.ez.ray_backend.RayOptions`).
    ``stop_at_env_step`` stops after the first checkpoint at or past that step, as an interruption would
    (returns None); ``resume=True`` then continues the run.
    """
    if backend not in ("local", "ray"):
        raise ConfigError(f"--backend {backend!r}; use 'local' or 'ray'")
    if backend == "ray":
        from .ray_backend import RayOptions, check_ray

        check_ray()
    # Installed before anything slow, so that a Ctrl-C at any point after this still ends in a checkpoint.
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(
            StopRequest(
                "ficc finetune: stopping - saving a checkpoint first (Ctrl-C again quits without saving)"
            )
        )
        if backend == "ray":
            from .ray_backend import cluster

            ray_options = ray_options or RayOptions()
            stack.enter_context(cluster(ray_options, torch.device(device).type))
        run = Run(
            env_id,
            out,
            model,
            preset,
            env_steps=env_steps,
            device=device,
            resume=resume,
            seed=seed,
            overrides=overrides,
            backend=backend,
        )
        try:
            if backend == "ray":
                from .ray_backend import train_ray

                return train_ray(run, ray_options, progress=progress, stop=stop)
            return _train_local(run, progress, stop_at_env_step, stop)
        finally:
            run.close()


def _train_local(
    run: Run, progress: bool, stop_at_env_step: int | None, stop: StopRequest
) -> dict[str, Any] | None:
    """The single-process backend: collection and learning interleave, paced by counters.

    A checkpoint is written only when every env is between episodes (exact resume), so a stop request
    lets the episodes in flight finish first; then the run saves and raises KeyboardInterrupt.
    """
    cfg, state, learner, buffer, rng = run.cfg, run.state, run.learner, run.buffer, run.rng
    collector = (
        None
        if state["finished"]
        else Collector(cfg, make_env_fns(run.env_id, cfg, True, cfg.num_envs), run.num_actions)
    )
    from tqdm import tqdm

    bar = tqdm(
        total=cfg.env_steps, initial=state["env_steps"], disable=not progress, unit="step", dynamic_ncols=True
    )

    def learn() -> None:
        sample = buffer.sample(cfg.batch_size, run.beta(), rng)
        batch = make_batch(buffer, sample, cfg, learner.target_net, run.num_actions, rng)
        buffer.update_priorities(sample.ids, run.train(batch))

    needs_reset = True
    try:
        while collector is not None and (state["env_steps"] < cfg.env_steps or collector.draining):
            if needs_reset:
                collector.reset([int(s) for s in rng.integers(0, 2**31 - 1, size=cfg.num_envs)])
                needs_reset = False
            remaining = cfg.env_steps - state["env_steps"]
            if remaining > 0:
                warm = state["env_steps"] < cfg.random_steps
                res = collector.step(learner.selfplay_net, rng, run.temperature(), warm, limit=remaining)
                for block in res.blocks:
                    buffer.push(block)
                state["env_steps"] += res.transitions
                bar.update(res.transitions)
                run.log_episodes(res.episode_returns, res.episode_lengths)
                if run.adapter is not None and res.actions is not None:
                    assert res.obs is not None and res.next_obs is not None
                    run.update_adapter(res.actions, latent_codes(run.ficc, res.obs, res.next_obs))
            # Learner steps due for the transitions collected so far.
            due = learner_target(cfg, state["env_steps"])
            while learner.step < due and len(buffer):
                learn()
                if learner.step % cfg.log_interval == 0:
                    recent = run.recent
                    bar.set_postfix(learner=learner.step, ret=f"{np.mean(recent):.1f}" if recent else "-")
            if run.eval_due():
                run.evaluate("periodic")
            if stop and state["env_steps"] < cfg.env_steps:
                if not collector.draining:
                    collector.drain()
                if collector.idle:
                    run.save_checkpoint()
                    raise KeyboardInterrupt
            if state["next_checkpoint"] is not None and state["env_steps"] >= state["next_checkpoint"]:
                if state["env_steps"] >= cfg.env_steps:
                    # The budget is spent; the final checkpoint follows the last learner steps.
                    state["next_checkpoint"] = None
                    collector.draining = False
                else:
                    if not collector.draining:
                        collector.drain()
                    if collector.idle:
                        while state["next_checkpoint"] <= state["env_steps"]:
                            state["next_checkpoint"] += cfg.checkpoint_interval
                        run.save_checkpoint()
                        needs_reset = True
                        collector.draining = False
                        if stop_at_env_step is not None and state["env_steps"] >= stop_at_env_step:
                            return None
            if state["env_steps"] >= cfg.env_steps and collector.draining:
                collector.draining = False
        # Whatever learner steps the schedule still owes (the last partial pacing window).
        while learner.step < cfg.learner_steps and len(buffer):
            learn()
        return run.finish()
    finally:
        bar.close()
        if collector is not None:
            collector.close()


__all__ = [
    "Run",
    "build_config",
    "finetune",
    "learner_target",
    "load_agent",
    "make_env_fns",
    "save_agent",
]
