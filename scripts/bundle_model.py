"""Turn a finished `ficc pretrain` run into a bundled zoo model (how the models in checkpoints/ were made).

    python scripts/bundle_model.py RUN_DIR --name ficc-tiny-breakout \
        --game BreakoutNoFrameskip-v4 --adapter-data data/Breakout-eval [--adapter-data ...] \
        --training-json training.json

For each game it fits the action adapter (Algorithm 1) on the first half of that game's held-out
labelled recording - the same half `ficc evaluate` fits its counting table on - and stores it as
`adapter.json` (one adapter per game under "games" for a multi-game model). It then writes the model
card and registers the checkpoint in checkpoints/registry.json with every file's sha256. Run
`ficc evaluate` on the run first, so metrics.json holds the evaluation.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from ficc_zoo.adapter import ActionAdapter
from ficc_zoo.checkpoint import load_checkpoint
from ficc_zoo.evaluate import infer_transitions, labelled_transitions, open_labelled
from ficc_zoo.hub import build_card
from ficc_zoo.registry import register_model


def fit_adapter(model, data: Path, max_transitions: int) -> ActionAdapter:  # type: ignore[no-untyped-def]
    store, _ = open_labelled(data, model.config.obs)
    trans = labelled_transitions(store, max_transitions)
    half = len(trans.frame) // 2
    codes = infer_transitions(model, store, trans, 256).codes[:half]
    actions = trans.action[:half]
    num_actions = int(json.loads((data / "collect.json").read_text())["num_actions"])
    adapter = ActionAdapter(
        num_actions, model.config.num_codes, allow_sharing=num_actions > model.config.num_codes
    )
    adapter.update(actions, codes)
    adapter.build()
    return adapter


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("--name", required=True)
    p.add_argument("--game", action="append", required=True)
    p.add_argument("--adapter-data", action="append", type=Path, required=True)
    p.add_argument("--description", default="")
    p.add_argument("--training-json", type=Path, help="JSON with the training facts for the registry")
    p.add_argument("--max-transitions", type=int, default=20_000)
    args = p.parse_args()
    if len(args.game) != len(args.adapter_data):
        p.error("give one --adapter-data per --game")

    final = args.run / "final"
    model = load_checkpoint(final)
    adapters = {g: fit_adapter(model, d, args.max_transitions) for g, d in zip(args.game, args.adapter_data)}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / args.name
        shutil.copytree(final, ckpt)
        if len(adapters) == 1:
            adapter = next(iter(adapters.values())).to_dict()
        else:
            adapter = {"games": {g: a.to_dict() for g, a in adapters.items()}}
        (ckpt / "adapter.json").write_text(json.dumps(adapter, indent=2) + "\n")
        for g, a in adapters.items():
            print(g, "mapping", a.mapping, "purity", a.stats()["adapter/purity"])
        card = build_card(ckpt, f"ficc-zoo/{args.name}", games=args.game)
        (ckpt / "README.md").write_text(str(card))
        training = json.loads(args.training_json.read_text()) if args.training_json else None
        repo = Path(__file__).resolve().parent.parent
        entry = register_model(
            repo / "checkpoints" / "registry.json",
            ckpt,
            args.name,
            games=args.game,
            description=args.description,
            training=training,
        )
    print("registered", entry.name, {k: v[:12] for k, v in entry.files.items()})


if __name__ == "__main__":
    main()
