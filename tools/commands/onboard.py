"""``coophaul onboard --root DIR --truck ID``: the truck runtime itself (see :mod:`onboard.runtime.loop`)."""

from __future__ import annotations

import argparse

from tools.cli import COMMANDS


def register(sub: argparse._SubParsersAction) -> None:
    from onboard.runtime.config import add_arguments

    p = sub.add_parser(
        "onboard",
        help=COMMANDS["onboard"],
        description="The onboard runtime of one truck: verifies and loads ROOT/current (refusing, with one line, "
        "a bundle whose signature or hashes fail or that is meant for another truck, site or observation "
        "layout), then runs its own ONNX actor at one decision per decision step, a Kalman-filtered pose, "
        "pure-pursuit driving and the safety layer in a 50 Hz loop, over CAN or MAVLink to its firmware and "
        "its peers. Runs until SIGINT/SIGTERM, then brakes and disarms. On a truck without the tools "
        "package, `python -m onboard.runtime` takes the same options.",
    )
    add_arguments(p)
    p.set_defaults(func=cmd_onboard)


def cmd_onboard(args: argparse.Namespace) -> int:
    from onboard.runtime.config import config_from_args
    from onboard.runtime.loop import run

    return run(config_from_args(args))
