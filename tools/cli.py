"""The ``coophaul`` command line: one entry point, a module per subcommand.

Each subcommand module in :mod:`tools.commands` exposes ``register(subparsers)``
which adds its parser and sets ``func``. User errors (:class:`CoophaulError`)
print one line and exit 2; success exits 0.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from pathlib import Path

from onboard.errors import CoophaulError


def check_dir_path(path: str | os.PathLike, option: str) -> None:
    """Refuse a ``path`` given as ``option`` that cannot become a directory — the first part of it that exists
    is not one — before anything is created."""
    for p in (Path(path), *Path(path).parents):
        if p.exists():
            if not p.is_dir():
                raise CoophaulError(f"{option}: {str(p)!r} is not a directory, got {str(path)!r}")
            return

# modules in tools.commands, in --help order; a command whose module is not installed is not offered
COMMANDS = ("train", "evaluate", "reproduce", "export", "keys", "site", "sim", "onboard", "flash", "monitor", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coophaul",
        description="Autonomous RC dump trucks that learn to cooperate (game-theoretic MA-DDPG), "
        "with no central coordinator.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        if importlib.util.find_spec(f"tools.commands.{name}") is not None:
            importlib.import_module(f"tools.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CoophaulError as exc:
        print(f"coophaul {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coophaul {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
