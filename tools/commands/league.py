"""``coophaul league --suite hard --swarms N --out DIR``: every method on every hard site, a leaderboard."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tools.cli import COMMANDS, check_dir_path
from tools.commands.reproduce import select_setups
from tools.commands.train import check_dask_address, parse_overrides


def register(sub: argparse._SubParsersAction) -> None:
    from trainer.league import SUITES

    p = sub.add_parser(
        "league",
        help=COMMANDS["league"],
        description="Trains the study's four setups, independent DDPG and centralised MADDPG (--swarms swarms "
        "each) on every site of the suite, runs the rules and random, and sets them against the optimum or "
        "its bounds (recorded, or solved here): LEADERBOARD.md, league.json and leaderboard.png in --out, "
        "with finish rates, median test steps with 95 % bootstrap intervals, ratios to the optimum (or "
        "bounds) and the best rule, and each site's winner. Rerun with the same arguments to resume: "
        "finished runs are reused, cut-off ones resumed.",
    )
    p.add_argument("--suite", choices=sorted(SUITES), default="hard", help="the sites (default: hard)")
    p.add_argument("--site", action="append", default=[], metavar="SITE",
                   help="these sites instead of the suite (a shipped name or a YAML path; repeat)")
    p.add_argument("--swarms", type=int, default=16, help="swarms per learned setup (default 16)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field of every learned setup")
    p.add_argument("--only", action="append", default=[], metavar="SETUP", help="train only these setups")
    p.add_argument("--limit-seconds", type=float, default=120.0,
                   help="CP-SAT seconds for a site with no recorded limit (default 120)")
    p.add_argument("--dask", metavar="ADDRESS", help="train on a Dask cluster: tcp://HOST:8786 or 'local'")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_league)


def cmd_league(args: argparse.Namespace) -> int:
    from onboard.contract.site import load_site
    from onboard.errors import CoophaulError
    from trainer.config import load_config
    from trainer.league import SUITES, league

    if args.swarms < 1:
        raise CoophaulError(f"--swarms: must be >= 1, got {args.swarms}")
    if not args.limit_seconds > 0:
        raise CoophaulError(f"--limit-seconds: must be > 0, got {args.limit_seconds}")
    setups = select_setups(args.only)
    sites = tuple(str(Path(s).resolve()) if Path(s).is_file() else s for s in args.site) or SUITES[args.suite]
    for site in sites:
        load_site(site)  # a bad site is refused before anything trains
    check_dir_path(args.out, "--out")
    check_dask_address(args.dask)
    overrides = parse_overrides(args.set)
    for setup in setups:
        load_config(setup.name, **overrides)
    runner = None
    if args.dask:
        from trainer.distributed import dask_runner

        runner = dask_runner(args.dask, say=None if args.quiet else _say)
    report = league(sites, args.swarms, args.out, overrides, setups=setups, quiet=args.quiet, runner=runner,
                    limit_seconds=args.limit_seconds, say=None if args.quiet else _say)
    if args.json:
        print(json.dumps(report, default=float))
    else:
        print((args.out / "LEADERBOARD.md").read_text())
    return 0


def _say(line: str) -> None:
    print(f"coophaul league: {line}", file=sys.stderr, flush=True)
