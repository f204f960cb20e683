"""``ficc list``, ``ficc info``, ``ficc pull`` and ``ficc push``: the model zoo from the command line."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("list", help="list the registered (bundled and team) models")
    p.add_argument("--game", help="only models for this env id, e.g. ALE/Breakout-v5")
    p.add_argument("--json", action="store_true", help="print the registry entries as JSON")
    p.set_defaults(func=run_list)

    p = subparsers.add_parser("info", help="card, metrics, files and load location of a model")
    p.add_argument("name", help="registered name, checkpoint directory or ORG/REPO[@REV]")
    p.add_argument("--json", action="store_true", help="print the details as JSON")
    p.set_defaults(func=run_info)

    p = subparsers.add_parser("pull", help="download a model (pinned, verified) into the local cache")
    p.add_argument("name", help="registered name or ORG/REPO[@REV] (a tag, branch or commit sha)")
    _remote_args(p)
    p.add_argument("--offline", action="store_true", help="only use the local cache (as HF_HUB_OFFLINE=1)")
    p.set_defaults(func=run_pull)

    p = subparsers.add_parser("push", help="publish a checkpoint to the Hub, a directory registry or git")
    p.add_argument("run_dir", type=Path, help="checkpoint directory (config.json + model.safetensors)")
    p.add_argument("target", help="ORG/REPO on the Hub, or a directory-registry path (absolute or ./...)")
    p.add_argument("--tag", help="tag the pushed revision, e.g. v1 (tags are never moved)")
    p.add_argument("--private", action="store_true", help="create the Hub repository as private")
    _remote_args(p)
    p.add_argument("--git-remote", metavar="URL", help="push ORG/REPO as a commit to this git remote instead")
    p.add_argument("--game", action="append", default=None, metavar="ENV_ID", help="env id (repeatable)")
    p.add_argument("--name", help="registry name to print in the registry line (default: the repo name)")
    p.set_defaults(func=run_push)

    p = subparsers.add_parser(
        "register", help="add a checkpoint to a registry.json, pinning its files by sha256"
    )
    p.add_argument("checkpoint", type=Path, help="checkpoint directory")
    p.add_argument("--name", required=True, help="registry name, e.g. ficc-tiny-breakout")
    p.add_argument("--game", action="append", required=True, metavar="ENV_ID", help="env id (repeatable)")
    p.add_argument(
        "--registry", type=Path, help="registry file (default: the bundled checkpoints/registry.json)"
    )
    p.add_argument("--description", default="", help="one line for `ficc list`")
    p.add_argument("--hub", metavar="ORG/REPO@SHA", help="also pin a Hub copy (a 40-hex commit sha)")
    p.add_argument("--tag", help="the tag of the Hub copy, for people (the sha is what is loaded)")
    p.add_argument("--no-bundle", action="store_true", help="do not copy the weights beside the registry")
    p.set_defaults(func=run_register)


def _remote_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--registry-dir", type=Path, help="use this directory registry instead of the Hub")
    p.add_argument("--endpoint", help="Hub endpoint (default $HF_ENDPOINT or https://huggingface.co)")


def _short(files: dict[str, str]) -> str:
    return ", ".join(f"{k} {v[:12]}" for k, v in sorted(files.items()))


def run_list(args: argparse.Namespace) -> int:
    from ficc_zoo.registry import list_models

    entries = list_models(game=args.game)
    if args.json:
        print(json.dumps([e.to_dict() for e in entries], indent=2, sort_keys=True))
        return 0
    if not entries:
        print("no registered models" + (f" for {args.game}" if args.game else ""))
        return 0
    rows = [("NAME", "GAMES", "PRESET", "WHERE", "DESCRIPTION")]
    for e in entries:
        where = "+".join(
            w
            for w, ok in (
                ("bundled", e.bundled_path is not None and e.bundled_path.is_dir()),
                ("hub", e.hub is not None),
                ("dir", e.registry_dir is not None),
            )
            if ok
        )
        rows.append((e.name, ",".join(e.games), e.preset, where or "missing", e.description[:60]))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    return 0


def _info_local(path: Path) -> dict[str, Any]:
    from ficc_zoo.checkpoint import METRICS_NAME, read_json_file, sha256_file
    from ficc_zoo.hub import CHECKPOINT_FILES, infer_preset

    return {
        "path": str(path),
        "preset": infer_preset(path),
        "metrics": read_json_file(path, METRICS_NAME) or {},
        "files": {f: sha256_file(path / f) for f in CHECKPOINT_FILES if (path / f).is_file()},
    }


def run_info(args: argparse.Namespace) -> int:
    from ficc_zoo.checkpoint import CARD_NAME
    from ficc_zoo.errors import CheckpointError
    from ficc_zoo.hub import cached_snapshot, parse_model_id
    from ficc_zoo.registry import get_entry

    name: str = args.name
    entry = get_entry(name) if "/" not in name and "@" not in name else None
    card_dir: Path | None = None
    if entry is not None:
        info: dict[str, Any] = {**entry.to_dict(), "load_order": entry.locations()}
        if entry.bundled_path is not None and entry.bundled_path.is_dir():
            card_dir = entry.bundled_path
        elif entry.hub is not None:
            card_dir = cached_snapshot(entry.hub.repo_id, entry.hub.revision)
    elif Path(name).expanduser().is_dir():
        card_dir = Path(name).expanduser()
        info = {"name": name, **_info_local(card_dir), "load_order": [f"local directory: {card_dir}"]}
    elif "/" in name and not name.startswith((".", "/", "~")):
        repo_id, rev = parse_model_id(name)
        card_dir = cached_snapshot(repo_id, rev)
        info = {"name": name, "repo_id": repo_id, "revision": rev}
        if card_dir is not None:
            info.update(_info_local(card_dir))
            info["load_order"] = [f"HF cache: {card_dir}"]
        else:
            info["load_order"] = [f"not cached: `ficc pull {name}` downloads it from the Hub"]
    else:
        raise CheckpointError(f"unknown model {name!r}; see `ficc list`, or pass a directory or ORG/REPO")
    card = (
        (card_dir / CARD_NAME).read_text()
        if card_dir is not None and (card_dir / CARD_NAME).is_file()
        else None
    )
    if args.json:
        print(json.dumps({**info, "card": card}, indent=2, sort_keys=True))
        return 0
    for key in ("name", "description", "games", "preset", "repo_id", "revision", "path"):
        if info.get(key):
            value = info[key]
            print(f"{key:12s} {', '.join(value) if isinstance(value, list) else value}")
    if info.get("training"):
        print(f"{'training':12s} {json.dumps(info['training'], sort_keys=True)}")
    print("files:")
    for fname, digest in sorted(info.get("files", {}).items()):
        print(f"  {fname:20s} sha256 {digest}")
    if info.get("metrics"):
        print("metrics:")
        for line in json.dumps(info["metrics"], indent=2, sort_keys=True).splitlines():
            print(f"  {line}")
    print("loads from (in order):")
    for line in info["load_order"]:
        print(f"  {line}")
    if card:
        print("card:")
        print(card.rstrip())
    return 0


def run_pull(args: argparse.Namespace) -> int:
    from ficc_zoo.hub import DirRegistry, parse_model_id, pull_from_hub
    from ficc_zoo.registry import get_entry, resolve_source

    name: str = args.name
    offline = True if args.offline else None
    entry = get_entry(name.partition("@")[0]) if "/" not in name else None
    if entry is not None:
        res = resolve_source(name, offline=offline, endpoint=args.endpoint)
        path, repo_id, revision, files = res.path, res.repo_id or "-", res.revision or "-", res.files
        print(f"{entry.name}: {res.kind} copy verified")
    else:
        repo_id, rev = parse_model_id(name)
        if args.registry_dir is not None:
            snap = DirRegistry(args.registry_dir).pull(repo_id, rev)
        else:
            snap = pull_from_hub(repo_id, rev, endpoint=args.endpoint, offline=offline)
        path, revision, files = snap.path, snap.revision, snap.files
    print(f"repo      {repo_id}")
    print(f"revision  {revision}")
    print(f"path      {path}")
    for fname, digest in sorted(files.items()):
        print(f"  {fname:20s} sha256 {digest}")
    return 0


def _is_path_target(target: str) -> bool:
    return target.startswith(("/", "./", "../", "~", "file://")) or Path(target).expanduser().is_dir()


def run_push(args: argparse.Namespace) -> int:
    from ficc_zoo.errors import ConfigError
    from ficc_zoo.hub import DirRegistry, PushResult, push_to_git, push_to_hub, validate_repo_id

    target: str = args.target
    if _is_path_target(target):
        if args.registry_dir is not None or args.git_remote:
            raise ConfigError("give the directory registry once: as TARGET or as --registry-dir, not both")
        registry_dir = Path(target.removeprefix("file://")).expanduser()
        base = re.sub(r"[^A-Za-z0-9._-]+", "-", args.run_dir.resolve().name).strip(".-") or "model"
        repo_id = validate_repo_id(f"local/{args.name or base}")
    else:
        registry_dir = args.registry_dir
        repo_id = validate_repo_id(target)
    result: PushResult
    if registry_dir is not None:
        result = DirRegistry(registry_dir).push(args.run_dir, repo_id, tag=args.tag, games=args.game)
    elif args.git_remote:
        result = push_to_git(args.run_dir, args.git_remote, repo_id, tag=args.tag, games=args.game)
    else:
        result = push_to_hub(
            args.run_dir, repo_id, tag=args.tag, private=args.private, endpoint=args.endpoint, games=args.game
        )
    ref = f"{repo_id}@{result.tag or result.revision}"
    print(f"pushed {args.run_dir} to {result.target} {result.location} as {repo_id}")
    print(f"commit   {result.revision}")
    if result.tag:
        print(f"tag      {result.tag}")
    extra = f" --registry-dir {result.location}" if result.target == "dir" else ""
    print(f"pull it: ficc pull {ref}{extra}")
    print("registry line (add to the 'models' list of a registry.json):")
    print(result.registry_line(args.name))
    return 0


def run_register(args: argparse.Namespace) -> int:
    from ficc_zoo.errors import ConfigError
    from ficc_zoo.hub import parse_model_id
    from ficc_zoo.registry import HubLocation, bundled_registry_path, register_model

    hub = None
    if args.hub:
        repo_id, rev = parse_model_id(args.hub)
        if rev is None:
            raise ConfigError("--hub needs ORG/REPO@<40-hex commit sha>; `ficc push` prints it")
        hub = HubLocation.from_dict({"repo_id": repo_id, "revision": rev, "tag": args.tag}, "--hub")
    registry = args.registry or bundled_registry_path()
    entry = register_model(
        registry,
        args.checkpoint,
        args.name,
        games=args.game,
        description=args.description,
        hub=hub,
        bundle=not args.no_bundle,
    )
    print(f"registered {entry.name} in {registry}")
    for line in entry.locations():
        print(f"  {line}")
    for fname, digest in sorted(entry.files.items()):
        print(f"  {fname:20s} sha256 {digest}")
    return 0
