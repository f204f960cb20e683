"""The Ray backend: pacing, the replay view, options, and CartPole end to end on a 2-CPU local cluster."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from ficc_zoo.cli.main import main

from ficc_zoo.errors import ConfigError, WorkerError
from ficc_zoo.ez.config import EZConfig
from ficc_zoo.ez.finetune import finetune, learner_target
from ficc_zoo.ez.networks import EZNetwork
from ficc_zoo.ez.ray_backend import (
    RayOptions,
    Storage,
    actor_name,
    env_allowance,
    plan_gpus,
    resource_shortfall,
)
from ficc_zoo.ez.reanalyze import make_batch
from ficc_zoo.ez.replay import EpisodeWriter, ReplayBuffer
from ficc_zoo.ez.selfplay import frame_codec

#: The CartPole run of the Ray test: the cartpole preset (20k env steps, 2,500 learner steps, 8 envs in
#: one self-play actor: the local backend's experiment), evaluated every 2.5k env steps as in the local
#: 3-seed table, with a checkpoint in the middle. The bar: a mean evaluation return >= 195 within the
#: 20k env steps (the single-process bar allows 30k).
CARTPOLE_RAY = {"eval_interval": 2_500, "checkpoint_interval": 10_000}


@pytest.fixture(scope="module")
def ray_cluster() -> Any:
    ray = pytest.importorskip("ray", reason="the Ray backend tests need ficc-zoo[ray] (part of [dev])")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=150_000_000, configure_logging=False)
    yield ray
    ray.shutdown()


# -- pure parts ------------------------------------------------------------------------------------
def test_allowance_keeps_the_replay_ratio() -> None:
    cfg = EZConfig.preset("cartpole")
    for lead in (1, 10, 100):
        for step in (0, 1, 7, 500, cfg.learner_steps - 1, cfg.learner_steps):
            allowed = env_allowance(cfg, step, lead)
            # Self-play may only get `lead` learner steps ahead: the learner is due at most that many more.
            assert learner_target(cfg, allowed) <= min(cfg.learner_steps, step + lead)
            assert allowed <= cfg.env_steps
        assert env_allowance(cfg, cfg.learner_steps, lead) == cfg.env_steps


def test_storage_blocks_selfplay_until_the_learner_catches_up() -> None:
    cfg = EZConfig.preset("cartpole", env_steps=2000, learner_steps=100, random_steps=1000)

    async def scenario() -> list[str]:
        storage = Storage(cfg.to_dict(), 0, 0, lead=10)
        events: list[str] = []
        granted = 0
        while True:  # fill the allowance of learner step 0
            task = asyncio.ensure_future(storage.acquire("w", 8))
            await asyncio.sleep(0.01)
            if not task.done():
                break
            g = (await task)[0]
            granted += g
            await storage.report("w", g, [], [], None, None)
        events.append(f"blocked at {granted}")
        assert granted == env_allowance(cfg, 0, 10) // 8 * 8
        await storage.set_learner_step(20)  # the learner moves on: the waiting worker gets its steps
        g, warm, temp, _ = await asyncio.wait_for(task, 1.0)
        events.append(f"granted {g} warm={warm} temp={temp}")
        await storage.stop()
        assert (await storage.acquire("w", 8))[0] == 0
        return events

    events = asyncio.run(scenario())
    assert events[0].startswith("blocked at") and events[1] == "granted 8 warm=False temp=1.0"


def test_storage_returns_a_dead_workers_grant_to_the_budget() -> None:
    cfg = EZConfig.preset("cartpole", env_steps=64, learner_steps=10, random_steps=8)

    async def scenario() -> tuple[int, int]:
        storage = Storage(cfg.to_dict(), 0, 0, lead=100)
        await storage.acquire("a", 8)
        await storage.release("a")  # died before reporting
        total = 0
        while (g := (await storage.acquire("b", 8))[0]) > 0:
            await storage.report("b", g, [], [], None, None)
            total += g
        return total, (await storage.poll())["done"]

    assert asyncio.run(scenario()) == (64, 64)


def test_storage_ignores_a_dead_incarnations_late_calls() -> None:
    cfg = EZConfig.preset("cartpole", env_steps=2000, learner_steps=100, random_steps=1000)

    async def scenario() -> tuple[int, int, int]:
        storage = Storage(cfg.to_dict(), 0, 0, lead=10)
        while storage._room() >= 8:
            g = (await storage.acquire("w#1", 8))[0]
            await storage.report("w#1", g, [], [], None, None)
        parked = asyncio.ensure_future(storage.acquire("w#1", 8))  # still queued when w#1 dies
        await asyncio.sleep(0.01)
        await storage.release("w#1")
        await storage.set_learner_step(100)
        late_grant = (await asyncio.wait_for(parked, 1.0))[0]
        await storage.report("w#1", 8, [1.0], [8], None, None)  # a late report of the dead one
        done_before = storage.done
        total = 0
        while (g := (await storage.acquire("w#2", 8))[0]) > 0:
            await storage.report("w#2", g, [], [], None, None)
            total += g
        return late_grant, done_before, storage.done

    late_grant, done_before, done = asyncio.run(scenario())
    assert late_grant == 0 and done == cfg.env_steps and done_before < cfg.env_steps


def test_replay_view_gives_the_same_batch_as_the_buffer() -> None:
    cfg = EZConfig.preset("cartpole", batch_size=16, block_size=20)
    codec, stack = frame_codec(cfg)
    buffer = ReplayBuffer(codec, stack, 10_000, cfg.priority_alpha)
    rng = np.random.default_rng(0)
    for _ in range(4):
        writer = EpisodeWriter(codec, stack, cfg.block_size, cfg.unroll_steps + cfg.td_steps)
        writer.reset(rng.normal(size=4).astype(np.float32))
        for t in range(37):
            done = t == 36
            policy = rng.dirichlet([1.0, 1.0]).astype(np.float32)
            for block in writer.step(int(rng.integers(2)), 1.0, 0.5, policy, rng.normal(size=4), done, False):
                buffer.push(block)
    torch.manual_seed(0)
    net = EZNetwork(cfg, 2).eval()
    sample = buffer.sample(cfg.batch_size, 0.4, np.random.default_rng(1))
    view, local = buffer.view(sample)
    assert len(view.blocks) < len(buffer.blocks) or len(view.blocks) == len(set(sample.blocks.tolist()))
    direct = make_batch(buffer, sample, cfg, net, 2, np.random.default_rng(2))
    via_view = make_batch(view, local, cfg, net, 2, np.random.default_rng(2))
    for name in ("obs", "actions", "mask", "target_value", "target_value_prefix", "target_policy", "ids"):
        np.testing.assert_array_equal(getattr(direct, name), getattr(via_view, name), err_msg=name)


def test_gpu_plan() -> None:
    opts = RayOptions(num_selfplay_workers=4, num_reanalyze_workers=6)
    assert plan_gpus(opts, 0.0, "cuda") == (0.0, 0.0)
    assert plan_gpus(opts, 4.0, "cpu") == (0.0, 0.0)
    sp, re = plan_gpus(opts, 4.0, "cuda")
    # The learner keeps half a GPU; the workers share the rest without oversubscribing it.
    assert sp > 0 and re > 0 and 4 * sp + 6 * re + 0.5 <= 4.0 + 1e-9
    assert plan_gpus(RayOptions(selfplay_gpus=0.1, reanalyze_gpus=0.2), 1.0, "cuda") == (0.1, 0.2)


def test_resource_shortfall_names_what_does_not_fit() -> None:
    two_cpus = {"CPU": 2.0}
    assert resource_shortfall(RayOptions(), 0.0, 0.0, two_cpus) is None
    assert (
        resource_shortfall(RayOptions(num_selfplay_workers=2, selfplay_cpus=0.5), 0.0, 0.0, two_cpus) is None
    )
    short = resource_shortfall(RayOptions(num_selfplay_workers=2), 0.0, 0.0, two_cpus)
    assert short is not None and "3 CPUs (2 self-play x 1 + 1 reanalysis x 1) but the cluster has 2" in short
    short = resource_shortfall(RayOptions(), 0.25, 0.5, {"CPU": 8.0})
    assert short is not None and "0.75 GPUs" in short and "has 0" in short and "CPU" not in short


def test_bad_options_and_flags_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match="num_selfplay_workers"):
        RayOptions(num_selfplay_workers=0)
    with pytest.raises(ConfigError, match="CPU shares"):
        RayOptions(selfplay_cpus=0)
    argv = [
        "finetune",
        "CartPole-v1",
        "--preset",
        "cartpole",
        "--model",
        "none",
        "--out",
        str(tmp_path / "r"),
    ]
    assert main([*argv, "--num-selfplay-workers", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--backend ray" in err
    assert not (tmp_path / "r").exists()


def test_missing_ray_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(ConfigError, match=r"ficc-zoo\[ray\]"):
        finetune("CartPole-v1", tmp_path / "r", None, "cartpole", backend="ray", progress=False)


# -- on a local Ray cluster -----------------------------------------------------------------------
def _kill_when(ray: Any, run_dir: Path, worker: str, env_step: int, killed: list[int]) -> threading.Thread:
    """Kill ``worker``'s actor once the run has logged ``env_step`` env steps."""

    def watch() -> None:
        metrics = run_dir / "metrics.jsonl"
        deadline = time.time() + 900
        while time.time() < deadline:
            if metrics.is_file():
                steps = [
                    json.loads(line)["step"] for line in metrics.read_text().splitlines() if line.strip()
                ]
                if steps and max(steps) >= env_step:
                    ray.kill(ray.get_actor(actor_name(run_dir, worker)))
                    killed.append(max(steps))
                    return
            time.sleep(0.2)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.slow
def test_cartpole_learns_on_ray_and_survives_a_killed_selfplay_actor(
    ray_cluster: Any, tmp_path: Path
) -> None:
    run_dir = tmp_path / "ray"
    killed: list[int] = []
    watcher = _kill_when(ray_cluster, run_dir, "selfplay-0", 8000, killed)
    opts = RayOptions(num_selfplay_workers=1, num_reanalyze_workers=1)
    res = finetune(
        "CartPole-v1",
        run_dir,
        None,
        "cartpole",
        overrides=CARTPOLE_RAY,
        progress=False,
        backend="ray",
        ray_options=opts,
    )
    watcher.join(timeout=5)
    assert res is not None and killed, "the watcher never killed the actor"
    print("ray cartpole evaluations:", [e["mean_return"] for e in res["evaluations"]], "killed at", killed)
    # The run went on: the whole budget was collected and trained, the dead worker was restarted once.
    assert res["env_steps"] == 20_000 and res["learner_steps"] == 2500
    assert res["backend"]["worker_restarts"] == {"selfplay-0": 1}
    assert "selfplay-0 failed" in (run_dir / "workers.log").read_text()
    # It learns: CartPole is balanced for >= 195 steps on average at an evaluation within the budget.
    # (At this budget the agent's evaluation returns still swing between ~100 and 500 from one
    # evaluation to the next, in both backends, so the bar is not put on the last one alone.)
    assert max(e["mean_return"] for e in res["evaluations"]) >= 195, res["evaluations"]
    assert (run_dir / "agent" / "model.safetensors").is_file()
    assert json.loads((run_dir / "run.json").read_text())["backend"] == "ray"


@pytest.mark.slow
def test_a_worker_out_of_restarts_stops_the_run_and_resume_continues(
    ray_cluster: Any, tmp_path: Path
) -> None:
    run_dir = tmp_path / "ray"
    killed: list[int] = []
    watcher = _kill_when(ray_cluster, run_dir, "selfplay-0", 2600, killed)
    short = {"learner_steps": 300, "eval_interval": 0, "checkpoint_interval": 1000, "eval_episodes": 2}
    opts = RayOptions(max_worker_restarts=0)
    with pytest.raises(WorkerError, match=r"selfplay-0 failed 1 times.*--resume"):
        finetune(
            "CartPole-v1",
            run_dir,
            None,
            "cartpole",
            env_steps=4000,
            overrides=short,
            progress=False,
            backend="ray",
            ray_options=opts,
        )
    watcher.join(timeout=5)
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert state["run"]["env_steps"] >= 2000
    with pytest.raises(ConfigError, match="--backend ray"):
        finetune("CartPole-v1", run_dir, None, "cartpole", resume=True, progress=False)
    res = finetune("CartPole-v1", run_dir, None, "cartpole", resume=True, progress=False, backend="ray")
    assert res is not None and res["env_steps"] == 4000 and res["learner_steps"] == 300


@pytest.mark.slow
def test_atari_from_a_ficc_model_fills_the_adapter_on_ray(ray_cluster: Any, tmp_path: Path) -> None:
    """The FICC path through the actors: codes from the workers' LAG reach the driver's adapter."""
    from ficc_zoo.config import FICCConfig
    from ficc_zoo.ez.finetune import load_agent
    from ficc_zoo.model import FICCModel

    torch.manual_seed(0)
    model_dir = FICCModel(FICCConfig.preset("tiny")).save_pretrained(tmp_path / "ficc")
    overrides = {
        "batch_size": 8,
        "num_simulations": 3,
        "num_envs": 2,
        "eval_episodes": 1,
        "eval_envs": 1,
        "eval_max_episode_steps": 40,
        "adapter_interval": 50,
        "block_size": 40,
        "eval_interval": 0,
        "checkpoint_interval": 0,
        "log_interval": 5,
        "learner_steps": 20,
    }
    run = tmp_path / "run"
    opts = RayOptions(num_selfplay_workers=2, selfplay_cpus=0.5)
    res = finetune(
        "BreakoutNoFrameskip-v4",
        run,
        str(model_dir),
        "tiny",
        env_steps=200,
        overrides=overrides,
        progress=False,
        backend="ray",
        ray_options=opts,
    )
    assert res is not None and res["env_steps"] == 200 and res["learner_steps"] == 20
    adapter = res["adapter"]
    assert adapter["game"] == "Breakout" and adapter["adapter/transitions"] == 200
    mapping = adapter["mapping"]
    assert sorted(mapping.values()) == sorted(set(mapping.values()))
    agent = load_agent(run / "agent")
    assert agent.action_to_code.tolist() == [mapping[a] for a in range(4)]
    assert torch.equal(agent.action_codebook, FICCModel.from_pretrained(model_dir).vq.codebook.weight)


@pytest.mark.slow
def test_workers_that_do_not_fit_the_cluster_fail_before_the_run_starts(
    ray_cluster: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Two self-play + one reanalysis worker at 1 CPU each on a 2-CPU cluster: Ray would leave one
    # pending forever. The run must say so at once, and the corrected command must be able to start.
    out = tmp_path / "too-many"
    argv = ["finetune", "CartPole-v1", "--preset", "cartpole", "--model", "none", "--out", str(out)]
    argv += ["--backend", "ray", "--num-selfplay-workers", "2", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.count("\n") == 0 and "3 CPUs" in err and "the cluster has 2" in err and "--worker-cpus 0.5" in err
    )
    assert not out.exists()


@pytest.mark.slow
def test_a_stall_names_the_unplaced_worker_and_ctrl_c_still_saves(
    ray_cluster: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # With --address (a cluster that might autoscale) a layout that does not fit is only a warning; the
    # reanalysis actor then stays pending. The stall message must say why, and Ctrl-C must still save.
    run_dir = tmp_path / "stall"
    opts = RayOptions(num_selfplay_workers=2, address="auto", stall_warning_s=5.0)
    cfg = EZConfig.preset("cartpole")

    def interrupt_when_stalled() -> None:
        metrics = run_dir / "metrics.jsonl"
        deadline = time.time() + 300
        while time.time() < deadline:
            lines = metrics.read_text().splitlines() if metrics.is_file() else []
            if any(json.loads(line)["step"] >= cfg.random_steps for line in lines if line.strip()):
                break  # warm-up collected: the learner now waits for batches that cannot come
            time.sleep(0.2)
        time.sleep(3 * opts.stall_warning_s)
        os.kill(os.getpid(), signal.SIGINT)

    thread = threading.Thread(target=interrupt_when_stalled, daemon=True)
    thread.start()
    with pytest.raises(KeyboardInterrupt):
        finetune("CartPole-v1", run_dir, None, "cartpole", progress=False, backend="ray", ray_options=opts)
    thread.join(timeout=5)
    err = capsys.readouterr().err
    assert "warning: the Ray workers ask for 3 CPUs" in err
    assert "reanalyze-0 not started: Ray has no free CPUs / GPUs for them" in err
    state = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    # Saved by the Ctrl-C, not by the schedule (the first scheduled checkpoint is due much later).
    assert cfg.random_steps <= state["run"]["env_steps"] < cfg.checkpoint_interval


def test_cli_runs_the_ray_backend(
    ray_cluster: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli"
    argv = ["finetune", "CartPole-v1", "--preset", "cartpole", "--model", "none", "--out", str(out)]
    argv += ["--env-steps", "600", "--backend", "ray", "--num-selfplay-workers", "2", "--worker-cpus", "0.5"]
    argv += ["--no-progress", "--set", "eval_episodes=2", "--set", "eval_interval=0"]
    assert main(argv) == 0
    assert '"mean_return"' in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert results["backend"]["num_selfplay_workers"] == 2 and results["env_steps"] == 600
