"""Windows per second the sampler delivers through a DataLoader, for the tiny and paper observations.

    python benchmarks/sampler_throughput.py [--frames 6000] [--batches 60] [--workers 0 2]

Builds a temporary store of random frames (episodes of 400 frames) with ``ingest`` for each obs, then
times ``DataLoader(sampler.as_dataset(), batch_size=None, num_workers=N)`` over batches of 32 windows
of unroll 5 + stack 4 = 9 frames. The frames are random, so this measures gathering from the memory
map (page cache warm), not decoding.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from ficc_zoo.config import FICCConfig, ObsConfig
from ficc_zoo.data import WindowSampler, ingest


def build_store(root: Path, obs: ObsConfig, frames: int, episode: int = 400):
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, (frames, obs.height, obs.width, obs.frame_channels), dtype=np.uint8)
    terminals = np.zeros(frames, bool)
    terminals[episode - 1 :: episode] = True
    np.savez(root / "frames.npz", frames=data, terminals=terminals)
    return ingest(root / "frames.npz", root / "store", obs)


def measure(sampler: WindowSampler, workers: int, batches: int, pin: bool) -> float:
    ds = sampler.as_dataset(0, batches + max(2, 2 * workers))
    loader = DataLoader(ds, batch_size=None, num_workers=workers, pin_memory=pin)
    it = iter(loader)
    for _ in range(max(2, 2 * workers)):  # start-up and worker spawn are not throughput
        next(it)
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
    elapsed = time.perf_counter() - start
    assert batch.shape[0] == sampler.batch_size
    return batches * sampler.batch_size / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--batches", type=int, default=60)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--pin-memory", action="store_true", help="pin batches (useful only with CUDA)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch {args.batch_size}, window 9"
    )
    for preset in ("tiny", "paper"):
        config = FICCConfig.preset(preset)
        obs = config.obs
        window = config.unroll_steps + obs.frame_stack
        with tempfile.TemporaryDirectory() as tmp:
            store = build_store(Path(tmp), obs, args.frames)
            sampler = WindowSampler([store], window, batch_size=args.batch_size, seed=0)
            for workers in args.workers:
                rate = measure(sampler, workers, args.batches, args.pin_memory)
                mb = rate * window * int(np.prod(obs.frame_shape)) / 2**20
                print(
                    f"{preset:5s} {obs.height}x{obs.width}x{obs.frame_channels}  workers={workers}: "
                    f"{rate:9.0f} windows/s  ({mb:.0f} MiB/s)"
                )


if __name__ == "__main__":
    main()
