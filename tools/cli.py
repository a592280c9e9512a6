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
import signal
import sys
from pathlib import Path

from onboard.errors import CoophaulError
from tools.monitor import ros_env


def check_dir_path(path: str | os.PathLike, option: str) -> None:
    """Refuse a ``path`` given as ``option`` that cannot become a directory — the first part of it that exists
    is not one — before anything is created."""
    for p in (Path(path), *Path(path).parents):
        if p.exists():
            if not p.is_dir():
                raise CoophaulError(f"{option}: {str(p)!r} is not a directory, got {str(path)!r}")
            return

# modules in tools.commands, in --help order; a command whose module is not installed is not offered, and one
# whose packages are not (an onboard-only install on a truck has no torch, pydantic or rclpy) says so when run
COMMANDS = ("train", "evaluate", "reproduce", "league", "export", "keys", "site", "sim", "faults", "onboard",
            "flash", "monitor", "bench")
# the extra that brings a command's packages (the rest need the train extra's)
EXTRAS = {"monitor": "ros", "keys": "onboard", "onboard": "onboard", "flash": "onboard"}


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def stop_on_signals() -> None:
    """Make SIGTERM and SIGHUP unwind like Ctrl-C, through every clean-up on the way (the processes a command
    started, its temporary directories); :func:`main` then exits 130."""
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)


def _unavailable(sub: argparse._SubParsersAction, name: str, missing: str | None) -> None:
    """A stand-in for a command this install cannot run: listed, and refused in one line when run."""
    extra = EXTRAS.get(name, "train")
    p = sub.add_parser(name, help=f"(not in this install: needs {missing}, from the {extra} extra)", add_help=False)

    def refuse(_args: argparse.Namespace) -> int:
        raise _missing(missing, name)

    p.set_defaults(func=refuse, unavailable=True)


def _missing(module: str | None, command: str) -> CoophaulError:
    extra = EXTRAS.get(command, "train")
    return CoophaulError(f"needs the package {module!r}, which this install lacks: pip install "
                         f"'coophaul[{extra}]' (a coophaul[onboard] install runs `onboard`, `flash` and `keys`)")


OUR_PACKAGES = ("onboard", "trainer", "firmware_sim", "tools", "tests")


def _ours(exc: ModuleNotFoundError) -> bool:
    """A module of this project missing is a bug of ours, not an extra this install lacks."""
    return exc.name is None or exc.name.split(".")[0] in OUR_PACKAGES


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coophaul",
        description="Autonomous RC dump trucks that learn to cooperate (game-theoretic MA-DDPG), "
        "with no central coordinator.",
    )
    from onboard import __version__

    parser.add_argument("--version", action="version", version=f"coophaul {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        if importlib.util.find_spec(f"tools.commands.{name}") is None:
            continue
        try:
            importlib.import_module(f"tools.commands.{name}").register(sub)
        except ModuleNotFoundError as exc:
            if _ours(exc):
                raise
            _unavailable(sub, name, exc.name)
    return parser


def main(argv: list[str] | None = None) -> int:
    ros_env.apply(os.environ)  # ROS 2 (the monitor) on 127.0.0.1 only, unless the environment chose otherwise
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "unavailable", False):
        parser.parse_args(argv)  # argparse's own one-line error for what it does not know
    try:
        try:
            return int(args.func(args) or 0)
        except ModuleNotFoundError as exc:  # a package of an extra this install lacks
            if _ours(exc):
                raise
            raise _missing(exc.name, args.command) from None
    except CoophaulError as exc:
        print(f"coophaul {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coophaul {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
