"""EfficientZero throughput per preset: env steps/s of self-play and learner steps/s (reanalysis included).

Self-play: one vector-env step = one batched search over all envs (``num_simulations``) + env stepping.
Learner: one step = prioritised sampling + target plan + target-network inference + reanalysis search
over every valid root of 99% of the batch + the 5-step unrolled update. The replay is first filled with
random-action self-play on the real env. Medians over the repeats; the machine is shared, so compare
numbers from one run only.

    python benchmarks/ez_throughput.py --preset tiny --env BreakoutNoFrameskip-v4
    python benchmarks/ez_throughput.py --preset atari100k --env BreakoutNoFrameskip-v4 --learner-repeats 2
    python benchmarks/ez_throughput.py --preset cartpole --env CartPole-v1
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from ficc_zoo.ez.config import EZConfig
from ficc_zoo.ez.finetune import make_env_fns, probe_env
from ficc_zoo.ez.learner import Learner
from ficc_zoo.ez.networks import EZNetwork
from ficc_zoo.ez.reanalyze import make_batch
from ficc_zoo.ez.replay import ReplayBuffer
from ficc_zoo.ez.selfplay import Collector, frame_codec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--env", default="BreakoutNoFrameskip-v4")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--fill", type=int, default=600, help="random transitions put in the replay first")
    p.add_argument("--selfplay-repeats", type=int, default=20)
    p.add_argument("--learner-repeats", type=int, default=5)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = EZConfig.preset(args.preset)
    if args.batch_size:
        cfg = cfg.with_overrides(batch_size=args.batch_size)
    num_actions, _ = probe_env(args.env, cfg)
    torch.manual_seed(0)
    learner = Learner(cfg, EZNetwork(cfg, num_actions), device=args.device)
    codec, stack = frame_codec(cfg)
    buffer = ReplayBuffer(codec, stack, cfg.replay_capacity, cfg.priority_alpha)
    collector = Collector(cfg, make_env_fns(args.env, cfg, True, cfg.num_envs), num_actions)
    rng = np.random.default_rng(0)
    collector.reset(list(range(cfg.num_envs)))
    filled = 0
    while len(buffer) < args.fill:
        res = collector.step(learner.selfplay_net, rng, 1.0, True)
        filled += res.transitions
        for b in res.blocks:
            buffer.push(b)
    # CPU time as well as wall time: on a shared machine the process's CPU seconds are the stable figure.
    sp, sp_cpu = [], []
    for _ in range(args.selfplay_repeats):
        t, c = time.perf_counter(), time.process_time()
        res = collector.step(learner.selfplay_net, rng, 1.0, False)
        sp.append(res.transitions / (time.perf_counter() - t))
        sp_cpu.append(res.transitions / max(time.process_time() - c, 1e-9))
    plan_t, train_t, cpu_t = [], [], []
    for _ in range(args.learner_repeats):
        t, c = time.perf_counter(), time.process_time()
        sample = buffer.sample(cfg.batch_size, 0.4, rng)
        batch = make_batch(buffer, sample, cfg, learner.target_net, num_actions, rng)
        t1 = time.perf_counter()
        prios, _ = learner.train_step(batch)
        buffer.update_priorities(sample.ids, prios)
        t2 = time.perf_counter()
        plan_t.append(t1 - t)
        train_t.append(t2 - t1)
        cpu_t.append(time.process_time() - c)
    collector.close()
    total = [a + b for a, b in zip(plan_t, train_t)]
    out = {
        "preset": args.preset,
        "env": args.env,
        "threads": args.threads,
        "device": args.device,
        "num_envs": cfg.num_envs,
        "num_simulations": cfg.num_simulations,
        "batch_size": cfg.batch_size,
        "selfplay_env_steps_per_s": statistics.median(sp),
        "learner_steps_per_s": 1.0 / statistics.median(total),
        "selfplay_env_steps_per_cpu_s": statistics.median(sp_cpu),
        "learner_steps_per_cpu_s": 1.0 / statistics.median(cpu_t),
        "reanalysis_s_per_step": statistics.median(plan_t),
        "update_s_per_step": statistics.median(train_t),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
