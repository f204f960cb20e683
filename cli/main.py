"""Entry point of the ``ficc`` command.

Each sibling module that defines ``register(subparsers)`` contributes subcommands; ``register`` adds
a parser and sets ``func`` to a ``run(args) -> int`` callable. Heavy imports (torch, gymnasium) happen
inside ``run`` so that ``ficc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from ficc_zoo import __version__
from ficc_zoo.errors import FICCError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ficc",
        description="FICC world models from action-free videos: collect, pretrain, evaluate, fine-tune, share.",
    )
    parser.add_argument("--version", action="version", version=f"ficc-zoo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    package = importlib.import_module("ficc_zoo.cli")
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name in ("main", "common") or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"ficc_zoo.cli.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except FICCError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(
            "interrupted; a training run continues from its last checkpoint when run again with --resume",
            file=sys.stderr,
        )
        return 130
    except OSError as err:
        # A full disk is the user's to fix, wherever it strikes; every write is atomic, so the old files stand.
        if err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        where = f" while writing {err.filename}" if err.filename else ""
        print(
            f"error: disk full{where}; nothing half-written was kept: free space and run the command again "
            "(with --resume for a training run)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
