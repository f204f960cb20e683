"""Batched MCTS throughput: ms per search (50 simulations, 18 actions by default), network excluded.

The recurrent function is trivial: it hands back pre-drawn random values, value prefixes and logits
and passes the gathered states through, so what is timed is the tree (selection, expansion,
backpropagation, min-max) plus the state-pool glue (stacking each simulation's states into the pool
and gathering the leaves' parents), the same parts as the reference's "C++ tree with its Python glue"
numbers. ``--states ez`` uses EfficientZero-sized torch states (hidden 64x6x6 float32, LSTM (h, c) of
(1, B, 512)); ``--states none`` has no states, which isolates the tree itself. Root noise is on, as in
self-play and reanalysis.

    python benchmarks/mcts_throughput.py
    python benchmarks/mcts_throughput.py --roots 8 64 --states none --repeats 20
    python benchmarks/mcts_throughput.py --profile 64
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
import torch

from ficc_zoo.ez.mcts import MCTSConfig, RecurrentOutput, SearchWorkspace, batched_search, dirichlet_noise

# The reference EfficientZero C++ tree with its Python glue on this machine kind (performance spec).
REFERENCE_MS = {8: 6.6, 64: 35.5, 256: 217.0, 1536: 1590.0}
TARGET_MS = {8: 10.0, 64: 35.5, 256: 108.0, 1536: 795.0}


class TrivialNet:
    """Pre-drawn outputs per simulation; states pass through untouched."""

    def __init__(self, roots: int, actions: int, simulations: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.value = rng.normal(size=(simulations, roots))
        self.value_prefix = rng.normal(scale=0.5, size=(simulations, roots))
        self.logits = rng.normal(size=(simulations, roots, actions))
        self.calls = 0

    def __call__(self, hidden: Any, lstm: Any, actions: np.ndarray) -> RecurrentOutput:
        k = self.calls % self.value.shape[0]
        self.calls += 1
        return RecurrentOutput(self.value[k], self.value_prefix[k], self.logits[k], hidden, lstm)


def make_roots(roots: int, actions: int, states: str, seed: int) -> tuple[Any, ...]:
    rng = np.random.default_rng(seed + 1)
    logits = rng.normal(size=(roots, actions))
    if states == "ez":
        hidden: Any = torch.randn(roots, 64, 6, 6)
        lstm: Any = (torch.zeros(1, roots, 512), torch.zeros(1, roots, 512))
    else:
        hidden, lstm = None, None
    return np.zeros(roots), np.zeros(roots), logits, hidden, lstm


def time_search(
    roots: int, actions: int, simulations: int, states: str, repeats: int, seed: int, fresh: bool = False
) -> tuple[list[float], list[float]]:
    """Wall-clock and process CPU ms per search. On a shared machine the CPU time is the better
    estimate of the wall time on an idle one (the search itself is single-threaded)."""
    cfg = MCTSConfig(num_simulations=simulations)
    times: list[float] = []
    cpu: list[float] = []
    for r in range(repeats + 1):  # the first run warms up allocators and caches
        net = TrivialNet(roots, actions, simulations, seed + r)
        value, vp, logits, hidden, lstm = make_roots(roots, actions, states, seed + r)
        noise = dirichlet_noise(np.random.default_rng(seed + r), roots, actions, cfg.root_dirichlet_alpha)
        t, c = time.perf_counter(), time.process_time()
        ws = SearchWorkspace() if fresh else None  # None: the thread's reused workspace
        batched_search(value, vp, logits, hidden, lstm, net, cfg, noise=noise, workspace=ws)
        if r:
            times.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
    return times, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roots", type=int, nargs="+", default=[8, 64, 256, 1536])
    ap.add_argument("--actions", type=int, default=18)
    ap.add_argument("--simulations", type=int, default=50)
    ap.add_argument("--states", choices=["ez", "none"], default="ez")
    ap.add_argument("--repeats", type=int, default=0, help="timed runs per size (0: about 3 s per size)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (state copies)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--fresh", action="store_true", help="no SearchWorkspace: every search allocates its memory anew"
    )
    ap.add_argument("--profile", type=int, default=0, help="cProfile one search with this many roots")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if args.profile:
        import cProfile
        import pstats

        time_search(args.profile, args.actions, args.simulations, args.states, 1, args.seed)
        prof = cProfile.Profile()
        prof.enable()
        time_search(args.profile, args.actions, args.simulations, args.states, 3, args.seed)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return

    print(
        f"# {args.simulations} simulations, {args.actions} actions, states={args.states}, "
        f"torch threads={args.threads}, {'fresh memory' if args.fresh else 'reused workspace'}"
    )
    print(
        "| roots | median ms | min ms | median CPU ms | us per root | reference (C++ + glue) ms | target ms |"
    )
    print("|---|---|---|---|---|---|---|")
    for roots in args.roots:
        repeats = args.repeats
        if repeats <= 0:
            probe = time_search(roots, args.actions, args.simulations, args.states, 1, args.seed, args.fresh)[
                0
            ][0]
            repeats = int(min(30, max(3, 3000 / max(probe, 1e-3))))
        times, cpu = time_search(
            roots, args.actions, args.simulations, args.states, repeats, args.seed, args.fresh
        )
        med, med_cpu = statistics.median(times), statistics.median(cpu)
        ref = REFERENCE_MS.get(roots)
        tgt = TARGET_MS.get(roots)
        print(
            f"| {roots} | {med:.1f} | {min(times):.1f} | {med_cpu:.1f} | {1e3 * med_cpu / roots:.0f} | "
            f"{ref if ref is not None else '-'} | {tgt if tgt is not None else '-'} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
