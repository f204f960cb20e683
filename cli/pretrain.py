"""``ficc pretrain``: pretrain a FICC world model on one or more action-free recordings."""

from __future__ import annotations

import argparse
import sys

from .common import device, nonneg_int, positive_int

HELP = """\
presets (model + recipe):
  paper     Table 8 / Appendix D: 96x96 RGB x4, state 64x6x6, SGD 0.02 cosine -> 2e-4, batch 256, 50k steps
  large     EZ-L (3 residual blocks in R and D), otherwise paper; give several DATA for a multi-game model
  released  the authors' released code: 84x84 gray, SimSiam consistency, multi-scale difference decoder,
            LAG sum + BN, 1k-step stages (warm-up 1e-5 -> 0.02 over 4, decay to 2e-4 over 46), wd 0.01,
            batch 128, per-module clipping
  tiny      a CPU preset (not from the paper): 64x64 gray x4, 32 channels, multi-scale difference loss,
            Adam 2e-3 cosine -> 2e-4, batch 64, 3000 steps

--set takes model fields (num_codes=16, obs.height=84, quantize=false) and recipe fields prefixed
with train. (train.lr=0.01, train.checkpoint_every=500, train.augment.pad=0, train.threads=2).
Under torchrun (`torchrun --nproc_per_node N -m ficc_zoo.cli.main pretrain ...`) the global batch is
split across N DistributedDataParallel processes. Ctrl-C saves a checkpoint; --resume continues it exactly.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "pretrain",
        help="pretrain a FICC world model on action-free videos",
        description="Pretrain FICC (R, D, LAG) on recordings; several DATA give one multi-game model.",
        epilog=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "data", nargs="+", metavar="DATA", help="store dir, video, frame dir, .npy/.npz, `ficc collect` dir"
    )
    p.add_argument("--preset", default="paper", choices=("paper", "large", "tiny", "released"))
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (final/ holds the model)")
    p.add_argument("--steps", type=positive_int, help="training steps (default: the preset's)")
    p.add_argument("--batch-size", type=positive_int, help="global batch of windows (default: the preset's)")
    p.add_argument("--schedule", choices=("cosine", "released"), help="learning-rate schedule")
    p.add_argument("--device", type=device, default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument(
        "--resume", action="store_true", help="continue the run in RUN_DIR from its last checkpoint"
    )
    p.add_argument("--seed", type=nonneg_int, help="seed of init, sampling and augmentation (default 0)")
    p.add_argument("--checkpoint-every", type=positive_int, help="steps between checkpoints")
    p.add_argument("--workers", type=int, help="DataLoader workers (default: 0 on CPU, 4 on CUDA)")
    p.add_argument("--compile", action="store_true", help="torch.compile the objective")
    p.add_argument(
        "--no-progress", action="store_true", help="no progress bar (logs still go to metrics.jsonl)"
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", nargs="+")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from ficc_zoo.config import FICCConfig
    from ficc_zoo.data import open_dataset
    from ficc_zoo.pretrain import PretrainConfig, Trainer, apply_config_overrides

    overrides = [text for group in args.overrides for text in group]
    model_config, train_config = apply_config_overrides(
        FICCConfig.preset(args.preset), PretrainConfig.preset(args.preset), overrides
    )
    flags = {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "schedule": args.schedule,
        "seed": args.seed,
        "checkpoint_every": args.checkpoint_every,
        "num_workers": args.workers,
        "compile": True if args.compile else None,
        "progress": False if args.no_progress else None,
    }
    given = {k: v for k, v in flags.items() if v is not None}
    if given:
        train_config = PretrainConfig.from_dict({**train_config.to_dict(), **given})
    dev = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    stores = [open_dataset(path, model_config.obs) for path in args.data]
    trainer = Trainer(
        model_config, train_config, stores, args.out, device=dev, resume=args.resume, sources=args.data
    )
    if trainer.dist.is_main:
        where = f"{trainer.dist.world_size} processes" if trainer.dist.enabled else dev
        frames = sum(int(s.num_frames) for s in stores)
        print(
            f"pretraining {args.preset} on {len(stores)} dataset(s), {frames} frames, {where}; "
            f"steps {trainer.start_step} -> {train_config.steps}, batch {train_config.batch_size}; "
            f"run dir {args.out}",
            file=sys.stderr,
        )
    result = trainer.fit()
    if trainer.dist.enabled:
        import torch.distributed as dist

        dist.destroy_process_group()
    if not trainer.dist.is_main:
        return 130 if result.interrupted else 0
    if result.interrupted:
        print(
            f"interrupted at step {result.step}; checkpoint saved in {args.out}. Continue by running the "
            "same command with --resume",
            file=sys.stderr,
        )
        return 130
    best = f", best val loss {result.best_val:.4f}" if result.best_val is not None else ""
    print(f"done: {result.step} steps{best}; model in {result.final}", file=sys.stderr)
    return 0
