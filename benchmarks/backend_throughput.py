"""Env steps/s and learner steps/s of ``ficc finetune`` with the local and the Ray backend.

Each configuration runs the same short fine-tune (same preset, budget and seed) from scratch in a fresh
run directory and is timed end to end (warm-up, evaluation and checkpoints included); throughput is
total env steps (learner steps) over that wall time. Ray runs on a local cluster of ``--cpus`` CPUs
started once for all Ray configurations (its ~5 s start-up is not counted).

    python benchmarks/backend_throughput.py                                   # CartPole, 8k env steps
    python benchmarks/backend_throughput.py --env BreakoutNoFrameskip-v4 --preset tiny --env-steps 3000
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from ficc_zoo.ez.finetune import finetune
from ficc_zoo.ez.ray_backend import RayOptions

#: (label, None for local or the RayOptions)
LAYOUTS: list[tuple[str, RayOptions | None]] = [
    ("local", None),
    ("ray 1 self-play + 1 reanalysis", RayOptions(num_selfplay_workers=1, num_reanalyze_workers=1)),
    (
        "ray 2 self-play (0.5 CPU) + 1 reanalysis",
        RayOptions(num_selfplay_workers=2, num_reanalyze_workers=1, selfplay_cpus=0.5),
    ),
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--preset", default="cartpole")
    p.add_argument("--env-steps", type=int, default=8000)
    p.add_argument("--cpus", type=int, default=os.cpu_count() or 2)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args()
    torch.set_num_threads(1)
    import ray

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, opts in LAYOUTS:
            if opts is not None and not ray.is_initialized():
                ray.init(num_cpus=args.cpus, include_dashboard=False, configure_logging=False)
            t0 = time.perf_counter()
            res = finetune(
                args.env,
                Path(tmp) / label.replace(" ", "_"),
                None,
                args.preset,
                env_steps=args.env_steps,
                progress=False,
                backend="local" if opts is None else "ray",
                ray_options=opts,
            )
            wall = time.perf_counter() - t0
            assert res is not None
            row = {
                "layout": label,
                "wall_s": round(wall, 1),
                "env_steps_per_s": round(res["env_steps"] / wall, 1),
                "learner_steps_per_s": round(res["learner_steps"] / wall, 2),
                "final_return": res["final"]["mean_return"],
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{args.env} / {args.preset}, {args.env_steps} env steps, {args.cpus} CPUs")
    print("| layout | wall s | env steps/s | learner steps/s |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['layout']} | {r['wall_s']} | {r['env_steps_per_s']} | {r['learner_steps_per_s']} |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
