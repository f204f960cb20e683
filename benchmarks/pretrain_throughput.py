"""Pretraining throughput: samples/s, GFLOP/sample, achieved GFLOP/s, and the conv3x3 peak in this process.

A sample is one window (unroll_steps + frame_stack frames); a step is what ``ficc pretrain`` does per
batch: augmentation, forward, backward, gradient clipping and the SGD update (through the Trainer's own
``train_step``). The peak is a plain conv3x3 64->64 at 24x24, batch 256, forward + backward, with the
same threads and memory format, measured between the steps, so the ratio is robust to a noisy machine.

    python benchmarks/pretrain_throughput.py --preset paper --batch 32
    python benchmarks/pretrain_throughput.py --preset released --batch 32 --steps 4
    python benchmarks/pretrain_throughput.py --preset tiny --batch 64 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode


class ConvPeak:
    """conv3x3 64->64, 24x24, batch 256, forward + backward (input and weight grads)."""

    flops = 3 * 2 * 256 * 64 * 64 * 9 * 24 * 24

    def __init__(self, channels_last: bool):
        self.conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False)
        x = torch.randn(256, 64, 24, 24)
        if channels_last:
            self.conv = self.conv.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            x = x.to(memory_format=torch.channels_last)
        self.x = x.requires_grad_(True)
        self.run()  # warm-up: oneDNN picks and caches its kernels

    def run(self) -> tuple[float, float]:
        """(wall, process CPU) seconds of one forward + backward."""
        t, c = time.perf_counter(), time.process_time()
        self.conv(self.x).sum().backward()
        return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=("paper", "large", "tiny", "released"))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="timed steps (after one warm-up step)")
    ap.add_argument("--threads", type=int, default=0, help="0 = all cores")
    ap.add_argument("--channels-last", choices=("on", "off"), default="on")
    ap.add_argument("--no-malloc-tuning", action="store_true")
    ap.add_argument("--amp", choices=("on", "off"), default="off", help="bf16 autocast (CPU: avx512_bf16)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--set", dest="overrides", nargs="*", default=[], help="model/train overrides, as in the CLI"
    )
    args = ap.parse_args()

    from ficc_zoo.config import FICCConfig
    from ficc_zoo.pretrain import Learner, PretrainConfig, apply_config_overrides, cpu_cores

    threads = args.threads or cpu_cores()
    model_cfg, train_cfg = apply_config_overrides(
        FICCConfig.preset(args.preset), PretrainConfig.preset(args.preset), args.overrides
    )
    train_cfg = PretrainConfig.from_dict(
        {
            **train_cfg.to_dict(),
            "batch_size": args.batch,
            "threads": threads,
            "channels_last": args.channels_last,
            "tune_malloc": not args.no_malloc_tuning,
            "amp": args.amp,
            "val_batches": 0,
            "progress": False,
        }
    )
    o = model_cfg.obs
    window = model_cfg.unroll_steps + o.frame_stack
    shape = (args.batch, window, o.frame_channels, o.height, o.width)
    learner = Learner(model_cfg, train_cfg, device=args.device)
    # Random pixels: the step's cost does not depend on them.
    frames = torch.from_numpy(np.random.default_rng(0).integers(0, 256, size=shape, dtype=np.uint8))
    frames = frames.to(args.device)

    counter = FlopCounterMode(display=False)
    with counter:
        learner.train_step(0, frames)
    flops_per_sample = counter.get_total_flops() / args.batch

    # Step and peak alternate, so a machine whose load changes slows both alike (medians of each).
    peak = ConvPeak(args.channels_last == "on") if args.device == "cpu" else None
    times, cpu_times, peak_times, peak_cpu = [], [], [], []
    for step in range(1, args.steps + 1):
        t, c = time.perf_counter(), time.process_time()
        learner.train_step(step, frames)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        cpu_times.append(time.process_time() - c)
        if peak is not None:
            wall, cpu = min(peak.run() for _ in range(2))
            peak_times.append(wall)
            peak_cpu.append(cpu)
    step_s = statistics.median(times)
    achieved = flops_per_sample * args.batch / step_s / 1e9
    peak_gflops = ConvPeak.flops / statistics.median(peak_times) / 1e9 if peak_times else float("nan")
    # CPU-time rates: what the process gets done per core-second it was given. On a machine shared
    # with other jobs they estimate the unloaded speed (exactly so with one thread).
    cpu_step = statistics.median(cpu_times) / threads
    cpu_peak = ConvPeak.flops / (statistics.median(peak_cpu) / threads) / 1e9 if peak_cpu else float("nan")
    cpu_achieved = flops_per_sample * args.batch / cpu_step / 1e9
    print(
        "| preset | batch | threads | channels_last | malloc tuning | amp | s/step | samples/s "
        "| GFLOP/sample | GFLOP/s | conv peak GFLOP/s | ratio | CPU-time: samples/s | GFLOP/s | peak | ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.preset} | {args.batch} | {threads} | {args.channels_last} | {not args.no_malloc_tuning} | "
        f"{args.amp} | {step_s:.3f} | {args.batch / step_s:.2f} | {flops_per_sample / 1e9:.2f} | "
        f"{achieved:.1f} | {peak_gflops:.1f} | {achieved / peak_gflops:.2f} | {args.batch / cpu_step:.2f} | "
        f"{cpu_achieved:.1f} | {cpu_peak:.1f} | {cpu_achieved / cpu_peak:.2f} |"
    )


if __name__ == "__main__":
    main()
