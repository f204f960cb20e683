"""``ficc collect`` (record episodes from a Gymnasium env) and ``ficc ingest`` (footage -> frame store)."""

from __future__ import annotations

import argparse
import sys

from .common import nonneg_int, positive_float, positive_int

COLLECT_EPILOG = """\
ALE games (ALE/Breakout-v5, PongNoFrameskip-v4, ...) are recorded with the EfficientZero protocol:
sticky actions off, frame skip 4 with the max over the last two frames, up to 30 no-op resets, raw
210x160 RGB frames at the agent's 15 steps/s, one lossless FFV1 .mkv per episode.

policies:
  random               uniform actions (default)
  epsilon:EPS          repeat the last action, a uniform one with probability EPS
  epsilon:EPS:M.zip    epsilon-greedy around a Stable-Baselines3 model
  sb3:M.zip            a Stable-Baselines3 model (PPO, A2C, DQN, ...), deterministic

--labels also writes episode_XXXX.labels.npz (actions, rewards, terminals), for `ficc evaluate` only,
and on ALE games identifiability.json (which actions give identical next frames, from cloned states).
"""

INGEST_EPILOG = """\
SOURCE is a video (mp4, avi, mkv, webm, gif, ...), a folder of videos (one episode each), a folder of
image frames (or of such folders), a .npy/.npz array (T, H, W[, C]) or a folder of them, a DQN Replay
log folder ($store$_observation_ckpt.N.gz, ...), or a `ficc collect` folder. Frames are cropped,
converted to gray or RGB and resized (INTER_AREA) as the model config says. Running it again on the
same footage with the same settings reuses the store.

examples:
  ficc ingest gameplay.mp4 --out data/pong --preset tiny --frame-skip 4
  ficc ingest recordings/ --out data/breakout --config checkpoints/breakout --crop 0,34,160,160
  ficc ingest dqn_replay/Pong/1/replay_logs --out data/pong-replay --preset released --checkpoints 0 1
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "collect",
        help="record episodes from a Gymnasium env as lossless videos (optionally with labels)",
        description="Record N agent steps of ENV_ID into DIR as lossless videos, one per episode.",
        epilog=COLLECT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument(
        "env_id", metavar="ENV_ID", help="Gymnasium id, e.g. ALE/Breakout-v5 or PongNoFrameskip-v4"
    )
    c.add_argument(
        "--steps", type=positive_int, required=True, help="agent steps to record, over all episodes"
    )
    c.add_argument("--out", required=True, metavar="DIR", help="folder to create (must be new or empty)")
    c.add_argument("--policy", default="random", help="random | epsilon:EPS[:MODEL.zip] | sb3:MODEL.zip")
    c.add_argument("--seed", type=int, default=0, help="seed of the env and the policy (default 0)")
    c.add_argument("--labels", action="store_true", help="also save true actions/rewards (evaluation only)")
    c.add_argument(
        "--identifiability-samples",
        type=nonneg_int,
        default=200,
        metavar="N",
        help="states probed for the identifiability ceiling with --labels on ALE (default 200)",
    )
    c.add_argument("--max-episode-steps", type=positive_int, help="cap per episode (ALE default 27000)")
    c.add_argument("--noop-max", type=nonneg_int, default=30, help="random no-ops at ALE resets (default 30)")
    c.add_argument("--overwrite", action="store_true", help="replace DIR if it already holds files")
    c.set_defaults(func=run_collect)

    i = subparsers.add_parser(
        "ingest",
        help="convert videos, frames, arrays or DQN Replay logs into a frame store for pretraining",
        description="Convert SOURCE once into a memory-mapped frame store at DIR, preprocessed for a model.",
        epilog=INGEST_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    i.add_argument(
        "source", metavar="SOURCE", help="video, folder, .npy/.npz, DQN Replay logs or collect dir"
    )
    i.add_argument("--out", required=True, metavar="DIR", help="store directory to create")
    i.add_argument(
        "--preset", default="paper", help="model preset whose preprocessing to use (default paper)"
    )
    i.add_argument("--config", metavar="CHECKPOINT", help="take the preprocessing from a checkpoint's config")
    i.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        nargs="+",
        metavar="KEY=VALUE",
        help="obs.height=84",
    )
    i.add_argument("--frame-skip", type=positive_int, default=1, help="keep 1 of every N source frames")
    i.add_argument("--fps", type=positive_float, help="agent step rate to resample videos to (instead of N)")
    i.add_argument(
        "--no-max-pool", action="store_true", help="keep the last frame of each group, not the max"
    )
    i.add_argument("--crop", metavar="X,Y,W,H", help="crop box in source pixels, applied before resizing")
    i.add_argument("--cuts", metavar="JSON", help='episode starts per video: {"run.mp4": [900, 1800]}')
    i.add_argument("--max-frames", type=positive_int, help="stop after this many stored frames")
    i.add_argument(
        "--checkpoints", type=nonneg_int, nargs="+", metavar="N", help="DQN Replay checkpoints to read"
    )
    i.add_argument("--allow-truncated", action="store_true", help="keep the frames of a truncated video")
    i.add_argument("--overwrite", action="store_true", help="replace a store of other footage at DIR")
    i.set_defaults(func=run_ingest)


def run_collect(args: argparse.Namespace) -> int:
    from ficc_zoo.data import collect

    meta = collect(
        args.env_id,
        args.steps,
        args.out,
        policy=args.policy,
        seed=args.seed,
        labels=args.labels,
        identifiability_samples=args.identifiability_samples,
        max_episode_steps=args.max_episode_steps,
        noop_max=args.noop_max,
        overwrite=args.overwrite,
    )
    print(
        f"recorded {meta['steps']} steps in {len(meta['episodes'])} episode(s), {meta['frames']} frames, "
        f"into {args.out}",
        file=sys.stderr,
    )
    if meta.get("identifiability"):
        import json
        from pathlib import Path

        ident = json.loads((Path(args.out) / meta["identifiability"]).read_text())
        print(
            f"identifiability ceiling {ident['ceiling']:.3f} over {len(ident['samples'])} states "
            f"(chance {1 / ident['num_actions']:.3f})",
            file=sys.stderr,
        )
    return 0


def run_ingest(args: argparse.Namespace) -> int:
    from ficc_zoo.config import FICCConfig, apply_overrides
    from ficc_zoo.data import ingest
    from ficc_zoo.preprocess import parse_crop

    if args.config:
        from ficc_zoo.checkpoint import read_config

        config = read_config(args.config)
    else:
        config = FICCConfig.preset(args.preset)
    config = apply_overrides(config, [text for group in args.overrides for text in group])
    store = ingest(
        args.source,
        args.out,
        config.obs,
        crop=parse_crop(args.crop) if args.crop else None,
        frame_skip=args.frame_skip,
        fps=args.fps,
        max_pool=not args.no_max_pool,
        cuts=args.cuts,
        max_frames=args.max_frames,
        replay_checkpoints=args.checkpoints,
        allow_truncated=args.allow_truncated,
        overwrite=args.overwrite,
    )
    h, w, ch = store.frame_shape
    labels = ", with labels" if store.labels is not None else ""
    verb = "reused" if store.reused else "wrote"
    print(
        f"{verb} store {store.path}: {store.num_frames} frames in {len(store.episodes)} episode(s), "
        f"{h}x{w} {'gray' if ch == 1 else 'RGB'}{labels} (from {store.meta['source_kind']} {args.source})",
        file=sys.stderr,
    )
    return 0
