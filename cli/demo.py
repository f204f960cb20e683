"""``ficc demo``: a bundled model on the real Atari game, what its latent actions mean, and figures."""

from __future__ import annotations

import argparse
from typing import Any

from .common import device, positive_int

DEFAULT_MODEL = "ficc-tiny-breakout"


def register(sub: Any) -> None:
    p = sub.add_parser(
        "demo",
        help="play a bundled model's game through the FICC wrapper, fit the adapter, draw figures",
        description=(
            "Load a bundled FICC model (no network), wrap its real ALE game with ficc_zoo.make_env, play "
            "random actions, build the action adapter (Algorithm 1) and print what each latent action "
            "means; then record a short labelled clip and write Figure 5 / Figure 6 style PNGs."
        ),
    )
    p.add_argument(
        "--model", default=DEFAULT_MODEL, help=f"registered name or checkpoint dir (default {DEFAULT_MODEL})"
    )
    p.add_argument("--env", default=None, help="env id (default: the model's first game)")
    p.add_argument("--steps", type=positive_int, default=600, help="agent steps to play (default 600)")
    p.add_argument("--out", default="ficc-demo", help="folder for the figures (default ./ficc-demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", type=device, default="cpu")
    p.set_defaults(func=run)


def _default_env(model: Any, requested: str | None) -> str:
    from ficc_zoo.errors import ConfigError

    if requested:
        return requested
    games = (getattr(model, "source", None) or {}).get("games") or []
    if not games:
        from ficc_zoo.registry import list_models

        name = (getattr(model, "source", None) or {}).get("name")
        games = next((e.games for e in list_models() if e.name == name), [])
    if not games:
        raise ConfigError("the model does not say which game it was trained on; pass --env ENV_ID")
    return str(games[0])


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    import ficc_zoo
    from ficc_zoo.data import collect
    from ficc_zoo.visualize import visualize

    model = ficc_zoo.load(args.model, device=args.device)
    env_id = _default_env(model, args.env)
    out = Path(args.out)
    print(f"model {args.model}: {model.config.obs.shape} pixels -> latent state {model.config.state_shape}")

    # By name (not the loaded instance) so the checkpoint's own adapter.json seeds the counting table;
    # rebuild often: a demo plays hundreds of steps, not the paper's thousands.
    env = ficc_zoo.make_env(env_id, model=args.model, device=args.device, adapter_every=100, seed=args.seed)
    model = env.model
    names = env.unwrapped.get_action_meanings() if hasattr(env.unwrapped, "get_action_meanings") else None
    env.reset(seed=args.seed)
    total_reward, episodes = 0.0, 0
    for _ in range(args.steps):
        _, reward, terminated, truncated, _info = env.step(env.action_space.sample())
        total_reward += float(reward)
        if terminated or truncated:
            episodes += 1
            env.reset()
    adapter = env.adapter
    mapping = adapter.build()
    stats = adapter.stats()
    env.close()
    print(
        f"played {args.steps} steps of {env_id} ({episodes} episodes ended, clipped reward {total_reward:.0f})"
    )
    print(
        f"action adapter M(a) (Algorithm 1) over {adapter.total} transitions (the checkpoint's adapter.json, "
        "if any, plus this play) and how often the LAG code agrees with it:"
    )
    purity = adapter.purity
    for a in range(adapter.num_actions):
        label = names[a] if names and a < len(names) else str(a)
        seen = int(adapter.counts[a].sum())
        share = "" if np.isnan(purity[a]) else f"{100 * purity[a]:5.1f}% of its {seen} transitions"
        print(f"  {label:>12} -> latent code {mapping[a]:2d}   {share}")
    print(
        f"agreement over the last {int(min(stats['adapter/transitions'], adapter.window))} transitions: "
        f"{100 * stats['adapter/agreement']:.1f}%, codes in use: {int(stats['adapter/codes_used'])}"
    )

    clip = out / "recording"
    collect(
        env_id,
        min(args.steps, 400),
        clip,
        seed=args.seed + 1,
        labels=True,
        identifiability_samples=0,
        overwrite=True,
    )
    written = visualize(model, clip, out, rollouts=3, observations=4)
    for name, path in written.items():
        print(f"wrote {name}: {path}")
    return 0
