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

# the modules in tools.commands, in --help order, with their one-line help. Only the command given is imported (the
# others' modules pull in torch, pydantic, ortools or rclpy): the list in --help is this table. A command whose
# module is not installed is not offered, and one whose packages are not (an install without the train extra has
# no torch or pydantic) is listed as such and says so in one line when run.
COMMANDS = {
    "train": "train swarms of trucks with MA-DDPG",
    "evaluate": "score a run's swarms on the test task",
    "reproduce": "the study's Tables 1-2 and Figures 5-8 with the baselines",
    "league": "train and test every method on every site of a suite; leaderboard",
    "export": "export a trained swarm as a signed ONNX bundle",
    "keys": "create the key pair that signs bundles, or the fleet's MAVLink key",
    "site": "validate, draw, solve a site map",
    "sim": "software-in-the-loop: the world, its firmware and one real runtime process per truck",
    "faults": "fault campaign: loss, latency, dropout, stalls, kills, injection, silence; the safety claim per row",
    "onboard": "run one truck's onboard runtime",
    "flash": "verify a bundle and install it on a truck (local dir or ssh)",
    "monitor": "watch the fleet in ROS 2 (and record it as MCAP)",
    "bench": "run a benchmark and print its figures",
}
# the extra that brings a command's packages (the rest need the train extra's), and the package that shows it there
EXTRAS = {"monitor": "ros", "keys": "onboard", "onboard": "onboard", "flash": "onboard"}
EXTRA_PACKAGE = {"train": "torch", "ros": "rclpy", "onboard": "onnxruntime"}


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


def invoked_command(argv: list[str]) -> str | None:
    """The command ``argv`` runs: its first word that is not an option, where that is a command."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The ``coophaul`` parser: ``command``'s own parser, the other commands listed from :data:`COMMANDS` without
    importing their modules."""
    parser = argparse.ArgumentParser(
        prog="coophaul",
        description="Autonomous RC dump trucks that learn to cooperate (game-theoretic MA-DDPG), "
        "with no central coordinator.",
    )
    from onboard import __version__

    parser.add_argument("--version", action="version", version=f"coophaul {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, text in COMMANDS.items():
        if importlib.util.find_spec(f"tools.commands.{name}") is None:
            continue
        if name != command:
            package = EXTRA_PACKAGE[EXTRAS.get(name, "train")]
            if importlib.util.find_spec(package) is None:
                _unavailable(sub, name, package)
            else:
                sub.add_parser(name, help=text, add_help=False)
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
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(invoked_command(argv))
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
    except BrokenPipeError:  # the reader went away (`coophaul site list | head`): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
