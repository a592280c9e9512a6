"""``coophaul reproduce [--swarms N] --out DIR``: the study's Tables 1-2 and Figures 5-8."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tools.cli import COMMANDS, check_dir_path
from tools.commands.train import check_dask_address, is_run, parse_overrides


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help=COMMANDS["reproduce"],
        description="Train N swarms of each of the study's setups (expectation vs maximum belief at fee 0.6; "
        "fee 0 vs fee 1 with the maximum belief) and the learned baselines (independent DDPG, centralised MADDPG) "
        "on the default site, test them, and write DIR/REPORT.md, report.json and PNG figures next to the "
        "study's numbers. A setup already trained in DIR is resumed or reused.",
    )
    p.add_argument("--swarms", type=int, default=64, help="swarms per setup (default 64)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a config field")
    p.add_argument("--only", action="append", default=[], metavar="SETUP", help="run only these setups")
    p.add_argument("--dask", metavar="ADDRESS", help="train on a Dask cluster: tcp://HOST:8786 or 'local'")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_reproduce)


def _check_reproduce_out(out: Path, setups: tuple) -> None:
    """A non-empty ``--out`` must be an earlier reproduction (its report.json or a setup's run), which it reuses;
    anything else is refused: the report and the setups' runs would be written among someone's files."""
    from onboard.errors import CoophaulError

    if not out.is_dir() or not any(out.iterdir()):
        return
    if (out / "report.json").is_file() or any(is_run(out / s.name) for s in setups):
        return
    raise CoophaulError(f"--out: {str(out)!r} already exists and is not an empty directory, nor a reproduction "
                        "(no report.json, no setup's run); choose a new --out")


def select_setups(only: list[str]) -> tuple:
    """The learned setups ``--only`` names (all of them when it names none); an unknown one is refused."""
    from onboard.errors import CoophaulError
    from trainer.reproduce import LEARNED_BASELINES, SETUPS

    setups = SETUPS + LEARNED_BASELINES
    if only:
        known = {s.name: s for s in setups}
        bad = [n for n in only if n not in known]
        if bad:
            raise CoophaulError(f"--only {bad[0]}: unknown setup (have: {', '.join(known)})")
        setups = tuple(known[n] for n in only)
    return setups


def cmd_reproduce(args: argparse.Namespace) -> int:
    from onboard.errors import CoophaulError
    from trainer.reproduce import LEARNED_BASELINES, SETUPS, reproduce

    if args.swarms < 1:
        raise CoophaulError(f"--swarms: must be >= 1, got {args.swarms}")
    setups = select_setups(args.only)
    check_dir_path(args.out, "--out")
    _check_reproduce_out(args.out, SETUPS + LEARNED_BASELINES)
    check_dask_address(args.dask)
    overrides = parse_overrides(args.set)
    from trainer.config import load_config

    for setup in setups:  # a bad --set is refused before the out directory or the optimum search
        load_config(setup.name, **overrides)
    runner = None
    if args.dask:
        from trainer.distributed import dask_runner

        def say(line: str) -> None:
            print(f"coophaul reproduce: {line}", file=sys.stderr, flush=True)

        runner = dask_runner(args.dask, say=None if args.quiet else say)
    report = reproduce(args.swarms, args.out, overrides, quiet=args.quiet, setups=setups,
                       runner=runner)
    if args.json:
        print(json.dumps(report, default=float))
    else:
        print((args.out / "REPORT.md").read_text())
    return 0
