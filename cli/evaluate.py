"""``ficc evaluate`` and ``ficc visualize``: is a pretrained model any good, at a glance, on a CPU."""

from __future__ import annotations

import argparse
import sys

from .common import device, nonneg_int, positive_float, positive_int


def register(subparsers: argparse._SubParsersAction) -> None:
    ev = subparsers.add_parser(
        "evaluate",
        help="score a model on held-out labelled recordings (action recoverability, codebook, control)",
        description=(
            "Score a FICC model on recordings made with `ficc collect ENV --labels`: "
            "counting-table accuracy, NMI and a linear probe of the latent actions against the true "
            "ones (beside chance and the identifiability ceiling), codebook health, controllability "
            "of the dynamics under inferred, adapter and random codes, and changed-pixel scores of "
            "the decoders. When MODEL is a checkpoint or run directory, the results are merged into "
            "its metrics.json and model card."
        ),
    )
    ev.add_argument("model", metavar="MODEL", help="checkpoint directory, run directory or zoo name")
    ev.add_argument(
        "--data",
        required=True,
        action="append",
        metavar="DIR",
        help="labelled recording (ficc collect --labels); repeat for several games",
    )
    ev.add_argument("--json", metavar="OUT", help="also write the full results to this JSON file")
    ev.add_argument(
        "--max-transitions", type=nonneg_int, default=20_000, help="transitions read per recording (0: all)"
    )
    ev.add_argument("--rollouts", type=nonneg_int, default=1000, help="unrolls scored for control and pixels")
    ev.add_argument(
        "--train-fraction", type=positive_float, default=0.5, help="leading share used for fitting"
    )
    ev.add_argument("--batch-size", type=positive_int, default=256)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--device", type=device, default="cpu")
    ev.add_argument(
        "--no-write", action="store_true", help="do not update the checkpoint's metrics.json / card"
    )
    ev.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    ev.set_defaults(func=run)

    vi = subparsers.add_parser(
        "visualize",
        help="PNG figures: dynamics unroll, latent-action effects, counting table, training curves",
        description=(
            "Draw the paper's Figure 5 (ground truth vs decoded unroll) and Figure 6 (next frame under each "
            "latent code), the adapter's counting table (needs labels) and, with --run, the training curves."
        ),
    )
    vi.add_argument("model", metavar="MODEL", help="checkpoint directory, run directory or zoo name")
    vi.add_argument("--data", required=True, metavar="DIR", help="a recording (labels optional)")
    vi.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files")
    vi.add_argument("--run", metavar="RUN_DIR", help="run directory whose metrics.jsonl gives the curves")
    vi.add_argument("--rollouts", type=positive_int, default=3, help="unrolls drawn in the rollout figure")
    vi.add_argument("--observations", type=positive_int, default=4, help="rows of the latent-effects figure")
    vi.add_argument("--max-transitions", type=nonneg_int, default=5000, help="transitions read (0: all)")
    vi.add_argument("--seed", type=int, default=0)
    vi.add_argument("--device", type=device, default="cpu")
    vi.set_defaults(func=run_visualize)


def run(args: argparse.Namespace) -> int:
    from ficc_zoo.errors import ConfigError
    from ficc_zoo.evaluate import (
        EvalConfig,
        format_report,
        merge_metrics,
        resolve_model,
        run_evaluation,
        update_card,
    )
    from ficc_zoo.io import atomic_write_json

    if not args.train_fraction < 1:
        raise ConfigError(f"--train-fraction {args.train_fraction} must be below 1 (e.g. 0.5)")
    cfg = EvalConfig(
        max_transitions=args.max_transitions,
        train_fraction=args.train_fraction,
        rollouts=args.rollouts,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    resolved = resolve_model(args.model, device=args.device)
    results = []
    for data in args.data:
        res = run_evaluation(resolved.model, data, cfg, progress=not args.quiet)
        results.append(res.metrics)
    print(format_report(results))
    if args.json:
        atomic_write_json(args.json, {"model": str(args.model), "results": results})
        print(f"\nwrote {args.json}")
    if resolved.checkpoint_dir is not None and not args.no_write:
        path = merge_metrics(resolved.checkpoint_dir, results)
        card = update_card(resolved.checkpoint_dir, results)
        print(f"updated {path}" + (f" and {card}" if card else ""))
    collapsed = [r["game"] for r in results if r["codebook"]["collapsed"]]
    if collapsed:
        print(
            f"warning: the codebook collapsed on {', '.join(collapsed)} (perplexity <= 1.5)", file=sys.stderr
        )
    return 0


def run_visualize(args: argparse.Namespace) -> int:
    from ficc_zoo.evaluate import resolve_model
    from ficc_zoo.visualize import visualize

    resolved = resolve_model(args.model, device=args.device)
    run_dir = args.run
    if run_dir is None and resolved.run_dir is not None:
        run_dir = resolved.run_dir
    written = visualize(
        resolved.model,
        args.data,
        args.out,
        run_dir=run_dir,
        rollouts=args.rollouts,
        observations=args.observations,
        max_transitions=args.max_transitions,
        seed=args.seed,
    )
    for name, path in written.items():
        print(f"{name}: {path}")
    skipped = [
        n for n in ("rollout", "latent_effects", "counting_table", "training_curves") if n not in written
    ]
    if skipped:
        print(f"skipped (data or model does not allow it): {', '.join(skipped)}")
    return 0
