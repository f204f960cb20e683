"""Memory stays flat once the replay buffer is full: RSS over a bounded EfficientZero run.

Runs ``ficc_zoo.ez.finetune`` in this process with a small ``replay_capacity`` and samples the resident
set size (``/proc/self/statm``) from a thread, pairing each sample with the env step and replay size
the run last logged. Once the buffer has been full for a while, RSS should stop growing: the fitted
slope (MiB per 1,000 env steps) over the full-buffer samples is the number to watch, beside the growth
of ``metrics.jsonl`` (one record per log interval, by design) and of the whole run directory.

    python benchmarks/memory_flat.py                                   # CartPole, MLP variant
    python benchmarks/memory_flat.py --env BreakoutNoFrameskip-v4 --preset tiny --env-steps 3000 --capacity 600
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ficc_zoo.ez.finetune import finetune
from ficc_zoo.logging_utils import read_metrics

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def last_progress(metrics: Path) -> tuple[int, int]:
    """(env step, replay transitions) of the last records in metrics.jsonl; (0, 0) before any."""
    step, replay = 0, 0
    try:
        lines = metrics.read_text().splitlines()[-50:]
    except OSError:
        return step, replay
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        step = max(step, int(record.get("step", 0)))
        replay = int(record.get("replay/transitions", replay))
    return step, replay


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--preset", default="cartpole")
    p.add_argument("--env-steps", type=int, default=4000)
    p.add_argument("--capacity", type=int, default=500, help="replay capacity in transitions")
    p.add_argument("--every", type=float, default=0.5, help="seconds between RSS samples")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="run directory (default: a temporary one)")
    p.add_argument("--csv", help="also write every sample to this CSV file")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    overrides: dict[str, Any] = {
        "replay_capacity": args.capacity,
        "batch_size": 16,
        "num_simulations": 4,
        "num_envs": 2,
        "eval_episodes": 2,
        "eval_envs": 2,
        "eval_max_episode_steps": 100,
        "checkpoint_interval": max(args.env_steps // 4, 1),
        "eval_interval": 0,
        "log_interval": 5,
        "block_size": 50,
    }
    run = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="ficc-memory-")) / "run"
    samples: list[tuple[float, int, int, float, int]] = []
    done = threading.Event()

    def watch() -> None:
        t0 = time.perf_counter()
        while not done.wait(args.every):
            metrics = run / "metrics.jsonl"
            step, replay = last_progress(metrics)
            size = metrics.stat().st_size if metrics.exists() else 0
            samples.append((time.perf_counter() - t0, step, replay, rss_mib(), size))

    watcher = threading.Thread(target=watch, daemon=True)
    start_rss = rss_mib()
    watcher.start()
    t0 = time.perf_counter()
    results = finetune(
        args.env, run, None, args.preset, env_steps=args.env_steps, overrides=overrides, progress=False
    )
    wall = time.perf_counter() - t0
    done.set()
    watcher.join()
    assert results is not None

    full_at = next((s for _, s, r, _, _ in samples if r >= args.capacity), None)
    print(
        f"{args.env} ({args.preset}), {args.env_steps} env steps, replay capacity {args.capacity}, {wall:.0f} s"
    )
    print(f"RSS before the run {start_rss:.0f} MiB; buffer full from env step {full_at}")
    print(f"{'time s':>7} {'env step':>8} {'replay':>7} {'RSS MiB':>8} {'log KiB':>8}")
    stride = max(1, len(samples) // 20)
    for t, step, replay, rss, size in samples[::stride]:
        print(f"{t:7.1f} {step:8d} {replay:7d} {rss:8.1f} {size / 1024:8.1f}")
    # Judge flatness on the samples well after the buffer filled (allocator warm-up excluded). Single
    # samples swing with transient batch buffers that glibc maps and unmaps, so compare window medians.
    settled = 2 * full_at if full_at is not None else None
    late = [(s, r) for _, s, _, r, _ in samples if settled is not None and s >= settled]
    if len(late) >= 8:
        steps = np.array([s for s, _ in late], dtype=float)
        late_rss = np.array([r for _, r in late])
        slope = float(np.polyfit(steps, late_rss, 1)[0]) * 1000 if np.ptp(steps) > 0 else 0.0
        windows = np.array_split(np.arange(len(late)), 4)
        medians = ", ".join(
            f"{int(steps[w[0]])}-{int(steps[w[-1]])}: {np.median(late_rss[w]):.0f}" for w in windows
        )
        print(
            f"full-buffer samples (env step >= {settled}): {len(late)}, RSS {late_rss.min():.0f}..."
            f"{late_rss.max():.0f} MiB, fitted slope {slope:+.2f} MiB per 1k env steps"
        )
        print(f"median RSS MiB per quarter (env steps): {medians}")
    else:
        print("too few samples after the buffer filled; raise --env-steps or lower --capacity")
    if args.csv:
        rows = ["time_s,env_step,replay,rss_mib,log_bytes"] + [",".join(map(str, row)) for row in samples]
        Path(args.csv).write_text("\n".join(rows) + "\n")
    records = read_metrics(run)
    log = (run / "metrics.jsonl").stat().st_size
    print(
        f"metrics.jsonl: {len(records)} records, {log / 1024:.1f} KiB "
        f"({log / max(args.env_steps, 1) * 1000 / 1024:.2f} KiB per 1k env steps); "
        f"run dir {dir_bytes(run) / 2**20:.1f} MiB"
    )


if __name__ == "__main__":
    main()
