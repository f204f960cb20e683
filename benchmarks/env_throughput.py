"""Throughput of the FICC env wrappers against the floor set by env stepping plus batched encoding.

For each number of envs N it measures, in agent steps (or images) per second:

- raw:     the unwrapped env (N = 1: Gymnasium AtariPreprocessing + stack; N > 1: ale-py's AtariVectorEnv),
- encode:  R alone on a batch of N observations,
- lag:     R plus the LAG on a batch of N (what the wrapper has to compute per step),
- wrapped: ``ficc_zoo.make_env(..., num_envs=N)`` stepping random actions (and with
  ``infer_latent_actions=False``: R only),

and the ratio wrapped / floor with floor = 1 / (1/raw + 1/encode) (target >= 0.8). Each number is the
median over ``--repeats`` rounds that each time all four once (the ratio is taken within a round). Run by hand, e.g.::

    python benchmarks/env_throughput.py --envs 1 8 --steps 400 --threads 1
    python benchmarks/env_throughput.py --preset paper --device cuda --envs 1 8 64
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ficc_zoo import FICCConfig, FICCModel, make_env
from ficc_zoo.envs import make_atari_env, make_atari_vector_env


def rate(fn: Callable[[], int], sync: Callable[[], None]) -> float:
    """Items/s of one run of ``fn`` (which returns how many items it did)."""
    sync()
    t0 = time.perf_counter()
    n = fn()
    sync()
    return n / (time.perf_counter() - t0)


def measure(
    model: FICCModel, game: str, n: int, steps: int, repeats: int, ale_threads: int | None
) -> dict[str, Any]:
    obs_cfg = model.config.obs
    device = next(model.parameters()).device
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    rng = np.random.default_rng(0)
    iters = max(1, steps // n)

    if n == 1:
        raw_env: Any = make_atari_env(game, obs_cfg, train=True, seed=0)
        raw_env.reset(seed=0)

        def raw() -> int:
            for _ in range(iters):
                _, _, term, trunc, _ = raw_env.step(int(rng.integers(4)))
                if term or trunc:
                    raw_env.reset()
            return iters

    else:
        venv = make_atari_vector_env(game, obs_cfg, n, train=True, seed=0, num_threads=ale_threads)
        venv.reset(seed=0)

        def raw() -> int:
            for _ in range(iters):
                venv.step(rng.integers(0, 4, size=n))
            return iters * n

    batch = torch.from_numpy(rng.integers(0, 256, (n, *obs_cfg.shape), dtype=np.uint8))

    @torch.inference_mode()
    def encode() -> int:
        for _ in range(iters):
            model.encode(batch.to(device))
        return iters * n

    @torch.inference_mode()
    def encode_lag() -> int:
        s = model.encode(batch.to(device))
        for _ in range(iters):
            s2 = model.encode(batch.to(device))
            model.infer_latent_action(s, s2).code.cpu()
            s = s2
        return iters * n

    extra = {"num_threads": ale_threads} if n > 1 else {}

    def stepper(infer: bool) -> Callable[[], int]:
        env = make_env(game, model=model, num_envs=n, seed=0, infer_latent_actions=infer, **extra)
        env.reset(seed=0)

        def run() -> int:
            for _ in range(iters):
                if n == 1:
                    _, _, term, trunc, _ = env.step(int(rng.integers(4)))
                    if term or trunc:
                        env.reset()
                else:
                    env.step(rng.integers(0, 4, size=n))
            return iters * n

        return run

    parts = {
        "raw": raw,
        "encode": encode,
        "encode+lag": encode_lag,
        "wrapped": stepper(True),
        "wrapped-no-lag": stepper(False),
    }
    for fn in parts.values():
        fn()  # warm-up: allocator, kernels, emulator caches
    # Rounds interleave the four measurements, so that load from other jobs hits them alike; the ratio
    # is taken within each round, then the median over rounds.
    rounds = [{name: rate(fn, sync) for name, fn in parts.items()} for _ in range(repeats)]
    for r in rounds:
        r["floor"] = 1.0 / (1.0 / r["raw"] + 1.0 / r["encode"])
        r["ratio"] = r["wrapped"] / r["floor"]
        r["ratio-no-lag"] = r["wrapped-no-lag"] / r["floor"]
    row: dict[str, Any] = {"envs": n}
    for key in ("raw", "encode", "encode+lag", "wrapped", "wrapped-no-lag", "floor", "ratio", "ratio-no-lag"):
        row[key] = statistics.median(r[key] for r in rounds)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--game", default="BreakoutNoFrameskip-v4")
    p.add_argument("--preset", default="tiny", help="FICCConfig preset of the (randomly initialised) model")
    p.add_argument("--model", default=None, help="a checkpoint directory or registered name instead")
    p.add_argument("--envs", type=int, nargs="+", default=[1, 8])
    p.add_argument("--steps", type=int, default=400, help="agent steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--ale-threads", type=int, default=None, help="ale-py vector env workers (default: make_env's)"
    )
    p.add_argument("--json", default=None, help="also write the rows to this file")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    if args.model is not None:
        from ficc_zoo.wrappers import resolve_model

        model, _ = resolve_model(args.model, args.device)
        name = args.model
    else:
        torch.manual_seed(0)
        model = FICCModel(FICCConfig.preset(args.preset)).to(args.device)
        name = f"{args.preset} (random init)"
    model.eval()
    rows = [measure(model, args.game, n, args.steps, args.repeats, args.ale_threads) for n in args.envs]
    obs = model.config.obs
    print(
        f"# {args.game}, model {name}, obs {obs.shape}, device {args.device}, torch threads {args.threads}, "
        f"ale threads {args.ale_threads if args.ale_threads is not None else 'default'}, "
        f"median of {args.repeats} rounds x {args.steps} steps"
    )
    print(
        "| envs | raw steps/s | encoder img/s | encoder+LAG img/s | wrapped steps/s | wrapped, no LAG | floor "
        "| wrapped / floor | no LAG / floor |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['envs']} | {r['raw']:,.0f} | {r['encode']:,.0f} | {r['encode+lag']:,.0f} | "
            f"{r['wrapped']:,.0f} | {r['wrapped-no-lag']:,.0f} | {r['floor']:,.0f} | {r['ratio']:.2f} | "
            f"{r['ratio-no-lag']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
