"""The Ray backend of ``ficc finetune``: self-play and reanalysis in actors, the learner in the driver.

Same experiment as the single-process backend, from the same :class:`~ficc_zoo.ez.finetune.Run`: the
actors run :class:`~ficc_zoo.ez.selfplay.Collector`, :func:`~ficc_zoo.ez.reanalyze.make_batch` and the
MCTS of :mod:`ficc_zoo.ez.search` unchanged; only who runs them differs.

::

    driver (learner, evaluation, checkpoints)
      |-- Storage      counters, pacing, published weights, episode stats / adapter pairs
      |-- Replay       the ReplayBuffer; hands out sampled blocks as ReplayViews
      |-- SelfPlay x N Collector over cfg.num_envs envs -> blocks to Replay
      '-- Reanalyze x M  sample + targets (target network) -> Batch to the driver

Back-pressure, not queues: a self-play worker blocks in ``Storage.acquire`` until the learner has caught up
(it may run ``RayOptions.selfplay_lead`` learner steps' worth of env steps ahead), the learner blocks in
``Storage.wait_progress`` until enough env steps exist for its next step, and each reanalysis worker has
at most ``prefetch`` batches in flight. A worker that dies is reported with its traceback (stderr and
``RUN_DIR/workers.log``) and restarted with a fresh seed, up to ``max_worker_restarts`` times each; then
the run stops with :class:`~ficc_zoo.errors.WorkerError` (``--resume`` continues from the last checkpoint).
:func:`cluster` checks the layout against the cluster's CPUs / GPUs before the run starts, since Ray
would leave an actor that does not fit pending forever.

Unlike the local backend, a run is not a deterministic function of its seed (actor timing decides which
data a batch sees), and ``--resume`` drops the episodes that were in flight at the checkpoint.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, WorkerError
from ..signals import StopRequest
from .config import EZConfig
from .finetune import Run, learner_target, make_env_fns
from .networks import EZNetwork
from .reanalyze import Batch, make_batch
from .replay import GameBlock, ReplayBuffer, ReplayView, Sample
from .selfplay import Collector, latent_codes, temperature


@dataclass(frozen=True)
class RayOptions:
    """How the Ray backend lays a run out over a cluster."""

    num_selfplay_workers: int = 1
    num_reanalyze_workers: int = 1
    #: Address of a running cluster (``ray start --head``), or None to start a local one.
    address: str | None = None
    #: CPUs of the local cluster (None: all of them); ignored with ``address``.
    num_cpus: int | None = None
    #: Object store of the local cluster in bytes (None: Ray's default).
    object_store_memory: int | None = None
    selfplay_cpus: float = 1.0
    reanalyze_cpus: float = 1.0
    #: GPU fractions per worker; None: 0 without CUDA, else the GPUs are shared as in ``plan_gpus``.
    selfplay_gpus: float | None = None
    reanalyze_gpus: float | None = None
    #: Torch threads per worker.
    worker_threads: int = 1
    #: Batches each reanalysis worker computes ahead of the learner.
    prefetch: int = 2
    max_worker_restarts: int = 3
    #: Learner steps self-play may run ahead of the learner (more: less waiting, staler self-play weights).
    selfplay_lead: int = 10
    #: Seconds without any progress after which the driver says what it is waiting for.
    stall_warning_s: float = 60.0

    def __post_init__(self) -> None:
        for name in (
            "num_selfplay_workers",
            "num_reanalyze_workers",
            "worker_threads",
            "prefetch",
            "selfplay_lead",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"RayOptions.{name}={getattr(self, name)} must be >= 1")
        if self.max_worker_restarts < 0:
            raise ConfigError("RayOptions.max_worker_restarts must be >= 0")
        if self.selfplay_cpus <= 0 or self.reanalyze_cpus <= 0:
            raise ConfigError("worker CPU shares (--worker-cpus) must be > 0; fractions such as 0.5 are fine")


def check_ray() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(
            "--backend ray needs Ray: pip install 'ficc-zoo[ray]' (or drop --backend for one process)"
        ) from None


def plan_gpus(options: RayOptions, gpus: float, device: str) -> tuple[float, float]:
    """GPU fractions (self-play, reanalysis) per worker.

    With CUDA the learner keeps half of GPU 0; reanalysis (batched target inference and search, the
    heavy part) shares 3/4 of what is left and self-play the rest. Explicit fractions win.
    """
    if device != "cuda" or gpus <= 0:
        return options.selfplay_gpus or 0.0, options.reanalyze_gpus or 0.0
    free = max(gpus - 0.5, 0.0)
    n_sp, n_re = options.num_selfplay_workers, options.num_reanalyze_workers
    # Rounded down: Ray accounts GPU fractions to 4 decimals, and the shares must not add up to more.
    sp = options.selfplay_gpus if options.selfplay_gpus is not None else math.floor(2500 * free / n_sp) / 1e4
    re = (
        options.reanalyze_gpus if options.reanalyze_gpus is not None else math.floor(7500 * free / n_re) / 1e4
    )
    return sp, re


def resource_shortfall(
    options: RayOptions, selfplay_gpus: float, reanalyze_gpus: float, resources: dict[str, float]
) -> str | None:
    """What the workers ask for beyond the cluster's CPUs / GPUs (None if they fit).

    Ray would otherwise leave the actors that do not fit pending forever, and the run would wait in
    silence for batches that never come.
    """
    n_sp, n_re = options.num_selfplay_workers, options.num_reanalyze_workers
    short = []
    for kind, sp, re in (
        ("CPU", options.selfplay_cpus, options.reanalyze_cpus),
        ("GPU", selfplay_gpus, reanalyze_gpus),
    ):
        need = n_sp * sp + n_re * re
        have = float(resources.get(kind, 0.0))
        if need > have + 1e-9:
            short.append(
                f"{need:g} {kind}s ({n_sp} self-play x {sp:g} + {n_re} reanalysis x {re:g}) but the cluster "
                f"has {have:g}"
            )
    return "the Ray workers ask for " + " and ".join(short) if short else None


def actor_name(run_dir: str | Path, worker: str) -> str:
    """The Ray actor name of ``worker`` (e.g. ``selfplay-0``) of the run in ``run_dir``: for ``ray.get_actor``."""
    digest = hashlib.sha1(str(Path(run_dir).resolve()).encode()).hexdigest()[:12]
    return f"ficc-{digest}-{worker}"


def env_allowance(cfg: EZConfig, learner_step: int, lead: int) -> int:
    """Env steps self-play may have taken while the learner is at ``learner_step``.

    The inverse of :func:`~ficc_zoo.ez.finetune.learner_target` plus ``lead`` learner steps of slack, so
    the replay ratio stays that of the local backend.
    """
    ahead = min(cfg.learner_steps, learner_step + lead)
    span = cfg.env_steps - cfg.random_steps
    return min(cfg.env_steps, cfg.random_steps + math.ceil(ahead * span / cfg.learner_steps))


# -- actors (plain classes; wrapped with ray.remote at run time so importing needs no Ray) ----------
def _worker_setup(threads: int) -> None:
    torch.set_num_threads(threads)


class Storage:
    """Counters and pacing. Async, so that waiting calls park without holding the actor."""

    def __init__(self, cfg: dict[str, Any], env_steps: int, learner_step: int, lead: int):
        self.cfg = EZConfig.from_dict(cfg)
        self.lead = lead
        self.reserved = env_steps  # granted to workers, reported or not
        self.done = env_steps  # reported by workers
        self.learner_step = learner_step
        self.stopped = False
        self.outstanding: dict[str, int] = {}
        #: Incarnations reported dead: their late calls must not touch the budget.
        self.dead: set[str] = set()
        self.weights: list[Any] = [0, None]  # [version, ObjectRef of a state dict]
        self.returns: list[float] = []
        self.lengths: list[int] = []
        self.actions: list[np.ndarray] = []
        self.codes: list[np.ndarray] = []
        self.cond = asyncio.Condition()

    def _room(self) -> int:
        return env_allowance(self.cfg, self.learner_step, self.lead) - self.reserved

    async def acquire(self, worker: str, n: int) -> tuple[int, bool, float, list[Any]]:
        """Block until ``n`` env steps may be taken (fewer only at the end of the budget).

        Returns (granted, random warm-up?, temperature, [weights version, weights ref]); 0 granted: stop.
        """
        cfg = self.cfg
        async with self.cond:
            await self.cond.wait_for(
                lambda: (
                    self.stopped
                    or self.reserved >= cfg.env_steps
                    or self._room() >= n
                    or (0 < cfg.env_steps - self.reserved < n and self._room() > 0)
                )
            )
            if self.stopped or self.reserved >= cfg.env_steps or worker in self.dead:
                return 0, False, 0.0, self.weights
            granted = min(n, cfg.env_steps - self.reserved)
            warm = self.reserved < cfg.random_steps
            self.reserved += granted
            self.outstanding[worker] = granted
            temp = temperature(cfg, self.learner_step / cfg.learner_steps)
            return granted, warm, temp, self.weights

    async def report(
        self,
        worker: str,
        transitions: int,
        returns: list[float],
        lengths: list[int],
        actions: np.ndarray | None,
        codes: np.ndarray | None,
    ) -> None:
        async with self.cond:
            if worker in self.dead:
                return  # its grant went back to the budget already; counting it again would overshoot
            granted = self.outstanding.pop(worker, transitions)
            self.reserved -= granted - transitions
            self.done += transitions
            self.returns += returns
            self.lengths += lengths
            if actions is not None and codes is not None:
                self.actions.append(actions)
                self.codes.append(codes)
            self.cond.notify_all()

    async def release(self, worker: str) -> None:
        """A worker died: what it was granted but never reported goes back to the budget.

        ``worker`` names one incarnation (a restarted worker gets a new one), so a call of the dead one
        that was still queued here cannot take or report steps afterwards.
        """
        async with self.cond:
            self.dead.add(worker)
            self.reserved -= self.outstanding.pop(worker, 0)
            self.cond.notify_all()

    async def set_learner_step(self, step: int) -> None:
        async with self.cond:
            self.learner_step = step
            self.cond.notify_all()

    async def publish(self, version: int, ref: list[Any]) -> None:
        self.weights = [version, ref[0]]

    async def wait_progress(self, done: int, timeout: float) -> None:
        """Return once more than ``done`` env steps are reported (or after ``timeout`` seconds)."""
        async with self.cond:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.cond.wait_for(lambda: self.done > done or self.stopped), timeout)

    async def poll(self) -> dict[str, Any]:
        """Counters, and the episode stats / adapter pairs reported since the last poll."""
        out = {
            "done": self.done,
            "returns": self.returns,
            "lengths": self.lengths,
            "actions": np.concatenate(self.actions) if self.actions else None,
            "codes": np.concatenate(self.codes) if self.codes else None,
        }
        self.returns, self.lengths, self.actions, self.codes = [], [], [], []
        return out

    async def stop(self) -> None:
        async with self.cond:
            self.stopped = True
            self.cond.notify_all()


class Replay:
    """The replay buffer in one actor; samples leave it as small :class:`ReplayView` s."""

    def __init__(self, buffer: ReplayBuffer, seed: int):
        self.buffer = buffer
        self.rng = np.random.default_rng(seed)

    def push(self, blocks: list[GameBlock]) -> None:
        for block in blocks:
            self.buffer.push(block)

    def size(self) -> int:
        return len(self.buffer)

    def sample(self, batch_size: int, beta: float) -> tuple[ReplayView, Sample] | None:
        if not len(self.buffer):
            return None
        return self.buffer.view(self.buffer.sample(batch_size, beta, self.rng))

    def update_priorities(self, ids: np.ndarray, priorities: np.ndarray) -> None:
        self.buffer.update_priorities(ids, priorities)

    def save(self, path: str) -> None:
        self.buffer.save(path)


def _ficc_from_payload(payload: tuple[dict[str, Any], dict[str, torch.Tensor]] | None) -> Any:
    if payload is None:
        return None
    from ..config import FICCConfig
    from ..model import FICCModel

    model = FICCModel(FICCConfig.from_dict(payload[0]))
    model.load_state_dict(payload[1])
    return model.eval()


class SelfPlay:
    """``cfg.num_envs`` envs and one batched search per step, paced by :class:`Storage`."""

    def __init__(
        self,
        name: str,
        env_id: str,
        cfg: dict[str, Any],
        net_args: tuple[int, int, int],
        ficc: tuple[dict[str, Any], dict[str, torch.Tensor]] | None,
        seed: int,
        threads: int,
        device: str,
    ):
        _worker_setup(threads)
        self.name = name
        self.cfg = EZConfig.from_dict(cfg)
        self.net = EZNetwork(self.cfg, *net_args).to(device).eval()
        self.ficc = _ficc_from_payload(ficc)
        self.collector = Collector(
            self.cfg, make_env_fns(env_id, self.cfg, True, self.cfg.num_envs), net_args[0]
        )
        self.rng = np.random.default_rng(seed)
        self.version = -1

    def ready(self) -> bool:
        return True

    def run(self, storage: Any, replay: Any) -> int:
        """Collect until the budget is spent or the run stops; returns the transitions collected."""
        import ray

        cfg, collector = self.cfg, self.collector
        collector.reset([int(s) for s in self.rng.integers(0, 2**31 - 1, size=cfg.num_envs)])
        total = 0
        pushing: Any = None
        while True:
            granted, warm, temp, (version, ref) = ray.get(storage.acquire.remote(self.name, cfg.num_envs))
            if granted == 0:
                break
            if version != self.version and ref is not None:
                self.net.load_state_dict(ray.get(ref))
                self.version = version
            res = collector.step(self.net, self.rng, temp, warm, limit=granted)
            codes = None
            if self.ficc is not None and res.actions is not None:
                assert res.obs is not None and res.next_obs is not None
                codes = latent_codes(self.ficc, res.obs, res.next_obs)
            if res.blocks:
                if pushing is not None:
                    ray.get(pushing)  # one push in flight: a slow replay actor slows self-play down
                pushing = replay.push.remote(res.blocks)
            storage.report.remote(
                self.name, res.transitions, res.episode_returns, res.episode_lengths, res.actions, codes
            )
            total += res.transitions
            if granted < cfg.num_envs:
                break  # the last steps of the budget
        if pushing is not None:
            ray.get(pushing)
        self.collector.close()
        return total


class Reanalyze:
    """Samples from :class:`Replay` and computes the targets with its copy of the target network."""

    def __init__(
        self,
        cfg: dict[str, Any],
        net_args: tuple[int, int, int],
        seed: int,
        threads: int,
        device: str,
    ):
        _worker_setup(threads)
        self.cfg = EZConfig.from_dict(cfg)
        self.num_actions = net_args[0]
        self.net = EZNetwork(self.cfg, *net_args).to(device).eval()
        self.rng = np.random.default_rng(seed)
        self.version = -1

    def ready(self) -> bool:
        return True

    def batch(self, replay: Any, beta: float, target: list[Any]) -> Batch | None:
        import ray

        version, ref = target
        if version != self.version:
            self.net.load_state_dict(ray.get(ref))
            self.version = version
        got = ray.get(replay.sample.remote(self.cfg.batch_size, beta))
        if got is None:
            return None
        view, sample = got
        return make_batch(view, sample, self.cfg, self.net, self.num_actions, self.rng)


# -- the driver -------------------------------------------------------------------------------------
class _Workers:
    """Starts, watches and restarts the self-play and reanalysis actors."""

    def __init__(self, run: Run, options: RayOptions, device: str):
        import ray

        self.ray = ray
        self.run, self.options = run, options
        cfg = run.cfg
        gpus = float(ray.cluster_resources().get("GPU", 0.0))
        self.sp_gpus, self.re_gpus = plan_gpus(options, gpus, device)
        self.worker_device = device if gpus > 0 else "cpu"
        net = run.learner.net
        num_codes = int(net.action_codebook.shape[0]) if net.latent_actions else 0
        code_dim = int(net.action_codebook.shape[1]) if net.latent_actions else 0
        self.net_args = (run.num_actions, num_codes, code_dim)
        self.cfg_dict = cfg.to_dict()
        ficc = run.ficc
        self.ficc_ref = (
            ray.put((ficc.config.to_dict(), {k: v.detach().cpu() for k, v in ficc.state_dict().items()}))
            if ficc is not None
            else None
        )
        self.storage: Any = (
            ray.remote(num_cpus=0)(Storage)
            .options(max_concurrency=1000)
            .remote(self.cfg_dict, run.state["env_steps"], run.learner.step, options.selfplay_lead)
        )
        self.replay: Any = ray.remote(num_cpus=0)(Replay).remote(ray.put(run.buffer), run.seed * 104_729 + 17)
        run.buffer = ReplayBuffer(run.buffer.codec, run.buffer.stack, 1, 1.0)  # the actor owns the data now
        run.replay_len = lambda: int(ray.get(self.replay.size.remote()))
        self.log = run.run_dir / "workers.log"
        self.restarts: dict[str, int] = {}
        self.starts = 0
        self.selfplay: dict[str, Any] = {}  # name -> actor
        self.incarnation: dict[str, str] = {}  # name -> the id its current actor reports under
        self.selfplay_runs: dict[Any, str] = {}  # run() ref -> name
        self.reanalyze: dict[str, Any] = {}
        self.pending: dict[Any, str] = {}  # batch ref -> reanalysis worker name
        self.unstarted: dict[str, Any] = {}  # worker name -> its ready() ref, until the actor is placed
        self.target: list[Any] = [0, None]
        for i in range(options.num_selfplay_workers):
            self._start_selfplay(f"selfplay-{i}")
        for i in range(options.num_reanalyze_workers):
            self._start_reanalyze(f"reanalyze-{i}")

    def _seed(self) -> int:
        self.starts += 1
        return self.run.seed * 1_000_003 + 7_919 * self.starts

    def _create(self, cls: type, name: str, cpus: float, gpus: float, *args: Any) -> Any:
        """A named actor; retried briefly because a killed actor's name is released asynchronously."""
        ray = self.ray
        for attempt in range(20):
            try:
                return (
                    ray.remote(cls)
                    .options(num_cpus=cpus, num_gpus=gpus, name=actor_name(self.run.run_dir, name))
                    .remote(*args)
                )
            except ValueError:
                if attempt == 19:
                    raise
                time.sleep(0.5)
        raise AssertionError("unreachable")

    def _start_selfplay(self, name: str) -> None:
        opts = self.options
        seed = self._seed()
        self.incarnation[name] = f"{name}#{self.starts}"
        actor = self._create(
            SelfPlay,
            name,
            opts.selfplay_cpus,
            self.sp_gpus,
            self.incarnation[name],
            self.run.env_id,
            self.cfg_dict,
            self.net_args,
            self.ficc_ref,
            seed,
            opts.worker_threads,
            self.worker_device if self.sp_gpus > 0 else "cpu",
        )
        self.selfplay[name] = actor
        self.unstarted[name] = actor.ready.remote()
        self.selfplay_runs[actor.run.remote(self.storage, self.replay)] = name

    def _start_reanalyze(self, name: str) -> None:
        opts = self.options
        self.reanalyze[name] = self._create(
            Reanalyze,
            name,
            opts.reanalyze_cpus,
            self.re_gpus,
            self.cfg_dict,
            self.net_args,
            self._seed(),
            opts.worker_threads,
            self.worker_device if self.re_gpus > 0 else "cpu",
        )
        self.unstarted[name] = self.reanalyze[name].ready.remote()

    def waiting_for_resources(self) -> list[str]:
        """Workers whose actor Ray has not placed yet (no free CPUs / GPUs for it)."""
        refs = list(self.unstarted.values())
        if refs:
            ready, _ = self.ray.wait(refs, num_returns=len(refs), timeout=0)
            self.unstarted = {n: r for n, r in self.unstarted.items() if r not in ready}
        return sorted(self.unstarted)

    def _failed(self, name: str, error: BaseException) -> None:
        """Report a dead worker with its traceback; restart it or stop the run."""
        text = "".join(traceback.format_exception(type(error), error, error.__traceback__))
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        with open(self.log, "a") as f:
            f.write(f"[{stamp}] worker {name} failed:\n{text}\n")
        count = self.restarts.get(name, 0) + 1
        self.restarts[name] = count
        last = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
        if count > self.options.max_worker_restarts:
            raise WorkerError(
                f"worker {name} failed {count} times (last: {last}); traceback in {self.log}; fix the cause "
                f"and continue with --resume"
            )
        print(
            f"ficc finetune: worker {name} failed ({last}); restarting it ({count}/"
            f"{self.options.max_worker_restarts}); traceback in {self.log}",
            file=sys.stderr,
        )
        self.run.logger.log(self.run.state["env_steps"], {f"workers/restarts/{name}": count})
        if name.startswith("selfplay"):
            self.ray.get(self.storage.release.remote(self.incarnation[name]))
            self._start_selfplay(name)
        else:
            self._start_reanalyze(name)

    def check_selfplay(self) -> bool:
        """Restart dead self-play workers; True while any is still collecting."""
        ready, _ = self.ray.wait(list(self.selfplay_runs), num_returns=len(self.selfplay_runs), timeout=0)
        for ref in ready:
            name = self.selfplay_runs.pop(ref)
            try:
                self.ray.get(ref)
            except Exception as e:  # any worker failure is reported, then handled
                self._failed(name, e)
        return bool(self.selfplay_runs)

    def publish(self, version: int, selfplay: bool, target: bool) -> None:
        learner = self.run.learner
        if selfplay:
            ref = self.ray.put({k: v.cpu() for k, v in learner.selfplay_net.state_dict().items()})
            self.storage.publish.remote(version, [ref])
        if target:
            ref = self.ray.put({k: v.cpu() for k, v in learner.target_net.state_dict().items()})
            self.target = [version, ref]

    def next_batch(self, beta: float, stopping: Callable[[], bool] = lambda: False) -> Batch | None:
        """A batch from the reanalysis pipeline (None if the replay is still empty or ``stopping()``)."""
        per_worker = {name: 0 for name in self.reanalyze}
        for name in self.pending.values():
            per_worker[name] = per_worker.get(name, 0) + 1
        for name, actor in self.reanalyze.items():
            for _ in range(self.options.prefetch - per_worker.get(name, 0)):
                self.pending[actor.batch.remote(self.replay, beta, self.target)] = name
        waited = 0.0
        while True:
            ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=5.0)
            if ready:
                break
            if stopping():
                return None
            self.check_selfplay()
            waited += 5.0
            if waited >= self.options.stall_warning_s:
                unplaced = self.waiting_for_resources()
                why = (
                    f"{', '.join(unplaced)} not started: Ray has no free CPUs / GPUs for them"
                    if unplaced
                    else "reanalysis is slow or stuck"
                )
                print(
                    f"ficc finetune: no batch from reanalysis for {waited:.0f} s ({why}); still waiting",
                    file=sys.stderr,
                )
                waited = 0.0
        ref = ready[0]
        name = self.pending.pop(ref)
        try:
            return self.ray.get(ref)
        except Exception as e:
            self._failed(name, e)
            for other in [r for r, n in self.pending.items() if n == name]:
                del self.pending[other]
            return None

    def wait_progress(self, done: int) -> None:
        self.ray.get(self.storage.wait_progress.remote(done, 5.0))

    def poll(self) -> dict[str, Any]:
        polled: dict[str, Any] = self.ray.get(self.storage.poll.remote())
        return polled

    def save_replay(self, path: Path) -> None:
        self.ray.get(self.replay.save.remote(str(path)))

    def shutdown(self) -> None:
        ray = self.ray
        try:
            ray.get(self.storage.stop.remote(), timeout=10)
            ray.wait(list(self.selfplay_runs), num_returns=len(self.selfplay_runs), timeout=30)
        except Exception:  # shutting down: the actors are killed below either way
            pass
        for actor in [*self.selfplay.values(), *self.reanalyze.values(), self.replay, self.storage]:
            ray.kill(actor)


@contextlib.contextmanager
def cluster(options: RayOptions, device: str) -> Iterator[None]:
    """Connect to ``options.address`` (or start a local cluster) and check that the workers fit.

    Entered before the run directory is touched, so that a layout the cluster cannot hold fails in one
    line and the same command, corrected, can start the run.
    """
    import ray

    started = False
    if not ray.is_initialized():
        ray.init(
            address=options.address,
            num_cpus=None if options.address else options.num_cpus,
            object_store_memory=None if options.address else options.object_store_memory,
            include_dashboard=False,
            log_to_driver=True,
            configure_logging=False,
        )
        started = True
    try:
        resources = ray.cluster_resources()
        sp_gpus, re_gpus = plan_gpus(options, float(resources.get("GPU", 0.0)), device)
        shortfall = resource_shortfall(options, sp_gpus, re_gpus, resources)
        if shortfall is not None:
            fix = (
                "give each worker a fraction of a CPU (--worker-cpus 0.5), use fewer workers or a bigger "
                "cluster (--address)"
            )
            if options.address is None:
                raise ConfigError(f"{shortfall}; {fix}")
            # A cluster with an autoscaler may still grow to fit them.
            print(
                f"ficc finetune: warning: {shortfall}; the rest wait until it grows ({fix})", file=sys.stderr
            )
        yield
    finally:
        if started:
            ray.shutdown()


def train_ray(
    run: Run, options: RayOptions, progress: bool = True, stop: StopRequest | None = None
) -> dict[str, Any]:
    """Run ``run`` on the Ray cluster that :func:`cluster` connected to; returns results.json."""
    cfg, state, learner = run.cfg, run.state, run.learner
    device = str(learner.device.type)
    workers: _Workers | None = None
    from tqdm import tqdm

    bar = tqdm(
        total=cfg.env_steps, initial=state["env_steps"], disable=not progress, unit="step", dynamic_ncols=True
    )
    try:
        if state["finished"]:
            return run.finish()
        workers = _Workers(run, options, device)
        version = 1
        workers.publish(version, selfplay=True, target=True)
        collecting = True
        while learner.step < cfg.learner_steps:
            if stop:
                # Episodes in flight are dropped on resume anyway: save now, without draining.
                run.save_checkpoint(workers.save_replay)
                raise KeyboardInterrupt
            polled = workers.poll()
            bar.update(polled["done"] - state["env_steps"])
            state["env_steps"] = polled["done"]
            run.log_episodes(polled["returns"], polled["lengths"])
            if run.adapter is not None and polled["actions"] is not None:
                before = run.adapter.mapping
                run.update_adapter(polled["actions"], polled["codes"])
                if run.adapter.mapping != before:
                    version += 1
                    workers.publish(version, selfplay=True, target=True)
            if collecting:
                collecting = workers.check_selfplay() and state["env_steps"] < cfg.env_steps
            if run.eval_due():
                run.evaluate("periodic")
            nxt = state["next_checkpoint"]
            if nxt is not None and cfg.env_steps > state["env_steps"] >= nxt:
                while state["next_checkpoint"] <= state["env_steps"]:
                    state["next_checkpoint"] += cfg.checkpoint_interval
                run.save_checkpoint(workers.save_replay)
            due = learner_target(cfg, state["env_steps"]) if collecting else cfg.learner_steps
            if learner.step >= due:
                workers.wait_progress(state["env_steps"])
                continue
            batch = workers.next_batch(run.beta(), lambda: bool(stop))
            if batch is None:
                workers.wait_progress(state["env_steps"])
                continue
            priorities = run.train(batch)
            workers.replay.update_priorities.remote(batch.ids, priorities)
            workers.storage.set_learner_step.remote(learner.step)
            sp = learner.step % cfg.selfplay_update_interval == 0
            tg = learner.step % cfg.target_update_interval == 0
            if sp or tg:
                version += 1
                workers.publish(version, selfplay=sp, target=tg)
            if progress and learner.step % cfg.log_interval == 0:
                recent = run.recent
                bar.set_postfix(learner=learner.step, ret=f"{np.mean(recent):.1f}" if recent else "-")
        polled = workers.poll()
        state["env_steps"] = polled["done"]
        run.log_episodes(polled["returns"], polled["lengths"])
        restarts = dict(workers.restarts)
        return run.finish(
            workers.save_replay,
            backend={
                "name": "ray",
                "num_selfplay_workers": options.num_selfplay_workers,
                "num_reanalyze_workers": options.num_reanalyze_workers,
                "worker_restarts": restarts,
            },
        )
    finally:
        bar.close()
        if workers is not None:
            workers.shutdown()


__all__ = [
    "RayOptions",
    "Reanalyze",
    "Replay",
    "SelfPlay",
    "Storage",
    "actor_name",
    "check_ray",
    "cluster",
    "env_allowance",
    "plan_gpus",
    "resource_shortfall",
    "train_ray",
]
