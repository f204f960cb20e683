"""``ficc finetune``: EfficientZero on one game, from scratch (``--model none``) or from a FICC model."""

from __future__ import annotations

import argparse
import json

from .common import device, nonneg_int, positive_int


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "finetune",
        help="train EfficientZero on a game, from scratch or from a pretrained FICC model",
        description=(
            "Full EfficientZero (batched MCTS, reanalysis, prioritised replay) on ENV_ID. With --model, R and D "
            "start from the FICC checkpoint, actions map to latent codes through the action adapter, and the "
            "pretrained parts train at lr 0.05 (0.2 elsewhere). Writes RUN_DIR/results.json and RUN_DIR/agent/."
        ),
    )
    p.add_argument(
        "env_id", metavar="ENV_ID", help="e.g. BreakoutNoFrameskip-v4, or CartPole-v1 with --preset cartpole"
    )
    p.add_argument(
        "--model",
        default=None,
        help="FICC model name, checkpoint directory or ORG/REPO; 'none' trains from scratch (required unless --resume)",
    )
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (created)")
    p.add_argument("--preset", default="atari50k", choices=["atari50k", "atari100k", "tiny", "cartpole"])
    p.add_argument(
        "--env-steps",
        type=positive_int,
        default=None,
        help="env step budget (rescales learner steps); with --resume, lengthens or shortens the run",
    )
    p.add_argument("--device", type=device, default="cpu")
    p.add_argument("--resume", action="store_true", help="continue RUN_DIR from its last checkpoint")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an EZConfig field, e.g. --set num_simulations=25 (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    ray = p.add_argument_group("Ray backend (pip install 'ficc-zoo[ray]'; see docs/efficientzero.md)")
    ray.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="local: one process, deterministic (default); ray: self-play and reanalysis in Ray actors",
    )
    ray.add_argument("--num-selfplay-workers", type=positive_int, default=1, metavar="N")
    ray.add_argument("--num-reanalyze-workers", type=positive_int, default=1, metavar="M")
    ray.add_argument(
        "--address", default=None, help="a running Ray cluster (e.g. auto, or HOST:6379); default: start one"
    )
    ray.add_argument(
        "--worker-cpus",
        type=float,
        default=1.0,
        metavar="C",
        help="CPUs each self-play / reanalysis worker reserves (fractions allowed, default 1)",
    )
    p.set_defaults(func=run)


def _overrides(items: list[str]) -> dict[str, object]:
    from ficc_zoo.config import parse_value
    from ficc_zoo.errors import ConfigError
    from ficc_zoo.ez.config import EZConfig

    defaults = EZConfig()
    out: dict[str, object] = {}
    for text in items:
        if "=" not in text:
            raise ConfigError(f"--set {text!r} is not KEY=VALUE; e.g. --set num_simulations=25")
        key, raw = (s.strip() for s in text.split("=", 1))
        if not hasattr(defaults, key) or key == "obs":
            raise ConfigError(f"--set {key}: unknown EZConfig field; see docs/efficientzero.md for the names")
        default = getattr(defaults, key)
        try:
            if isinstance(default, tuple):
                out[key] = tuple(float(v) for v in raw.split(","))
            else:
                out[key] = parse_value(raw, default)
        except ValueError:
            raise ConfigError(f"--set {key}={raw!r}: expected {type(default).__name__}") from None
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from ficc_zoo.errors import ConfigError
    from ficc_zoo.ez.finetune import finetune

    if args.threads:
        torch.set_num_threads(args.threads)
    ray_options = None
    ray_flags = args.num_selfplay_workers != 1 or args.num_reanalyze_workers != 1 or args.address
    if args.backend != "ray" and ray_flags:
        raise ConfigError("--num-*-workers and --address need --backend ray")
    if args.backend == "ray":
        from ficc_zoo.ez.ray_backend import RayOptions

        ray_options = RayOptions(
            num_selfplay_workers=args.num_selfplay_workers,
            num_reanalyze_workers=args.num_reanalyze_workers,
            address=args.address,
            selfplay_cpus=args.worker_cpus,
            reanalyze_cpus=args.worker_cpus,
        )
    if args.model is None and not args.resume:
        raise ConfigError("--model is required: a FICC model name or path, or 'none' to train from scratch")
    results = finetune(
        args.env_id,
        args.out,
        model=args.model,
        preset=args.preset,
        env_steps=args.env_steps,
        device=args.device,
        resume=args.resume,
        seed=args.seed,
        overrides=_overrides(args.set),
        progress=not args.no_progress,
        backend=args.backend,
        ray_options=ray_options,
    )
    if results is not None:
        final = results["final"]
        hns = f", HNS {final['hns']:.3f}" if final.get("hns") is not None else ""
        print(
            f"{args.env_id}: mean eval return {final['mean_return']:.2f} over {final['episodes']} episodes{hns} "
            f"after {results['env_steps']} env steps / {results['learner_steps']} learner steps; "
            f"results in {args.out}/results.json"
        )
        print(json.dumps({"mean_return": final["mean_return"], "hns": final["hns"]}))
    return 0
