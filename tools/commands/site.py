"""``coophaul site optimal|show|validate|baselines SITE``: checks, a picture, the exact optimum."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from onboard.errors import CoophaulError
from onboard.site import SHIPPED, load_site


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "site",
        help="validate, draw, solve a site map",
        description="Work with site maps. SITE is a shipped site name "
        f"({', '.join(SHIPPED)}) or a path to a YAML site map.",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    v = actions.add_parser("validate", help="check a site map and print its sha256; one-line error naming the bad "
                           "field")
    v.add_argument("site", metavar="SITE")
    v.add_argument("--json", action="store_true", help="print a JSON summary")
    v.set_defaults(func=cmd_validate)

    s = actions.add_parser("show", help="draw the site map to a PNG")
    s.add_argument("site", metavar="SITE")
    s.add_argument("--out", type=Path, default=Path("map.png"),
                   help="PNG to write (default: map.png; .png is added to a name without a suffix)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_show)

    o = actions.add_parser(
        "optimal",
        help="fewest steps to finish the test task, by exact search",
        description="Breadth-first search over the joint state of all trucks for the fewest steps that "
        "finish the test task; prints the plan. Where the state space is too large it says so and "
        'prints bounds ("exact": false).',
    )
    o.add_argument("site", metavar="SITE")
    o.add_argument("--max-states", type=int, default=4_000_000, help="give up exact search past this many states")
    o.add_argument("--json", action="store_true")
    o.set_defaults(func=cmd_optimal)

    b = actions.add_parser(
        "baselines", help="random, shortest-path and greedy dispatcher test steps next to the optimum"
    )
    b.add_argument("site", metavar="SITE")
    b.add_argument("--episodes", type=int, default=64, help="episodes for the random baseline")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_baselines)


def _world_refuses(site: object) -> str | None:
    """Why the physical world (firmware_sim, coophaul sim) cannot run ``site`` though training can, or None."""
    from onboard.drive_profile import DriveProfile

    try:
        DriveProfile(site).check_starts()  # type: ignore[arg-type]
    except CoophaulError as exc:
        return str(exc)
    return None


def _summary(site_arg: str) -> dict:
    s = load_site(site_arg)
    g = s.graph
    return {
        "site": s.name,
        "source": s.source,
        "sha256": s.sha256,
        "nodes": len(s.nodes),
        "edges": len(s.edges),
        "single_lane_edges": sum(e.single_lane for e in s.edges),
        "cells": g.n_cells,
        "trucks": s.n_trucks,
        "actions": 1 + g.max_degree,
        "task": s.task.__dict__,
        "physical_world_refuses": _world_refuses(s),
    }


def cmd_validate(args: argparse.Namespace) -> int:
    info = _summary(args.site)
    if args.json:
        print(json.dumps(info))
    else:
        print(
            f"{info['site']}: ok ({info['nodes']} nodes, {info['edges']} edges, "
            f"{info['single_lane_edges']} single-lane, {info['cells']} cells, {info['trucks']} trucks), "
            f"sha256 {info['sha256']}"
        )
    if info["physical_world_refuses"] and not args.json:
        print(f"coophaul site: note: valid for training, but the simulated world and real trucks cannot run it: "
              f"{info['physical_world_refuses']}", file=sys.stderr)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    out: Path = args.out
    if out.is_dir():
        raise CoophaulError(f"--out: is a directory, give a PNG file name, got {str(out)!r}")
    if not out.suffix:
        out = out.with_suffix(".png")  # what matplotlib would write; printed as written
    elif out.suffix.lower() != ".png":
        raise CoophaulError(f"--out: must be a .png file, got {str(out)!r}")
    site = load_site(args.site)
    from tools.site_plot import draw_site

    try:
        out = draw_site(site, out)
    except OSError as exc:
        raise CoophaulError(f"--out: cannot write {str(out)!r} ({exc.strerror or type(exc).__name__})") from None
    print(json.dumps({"site": args.site, "png": str(out)}) if args.json else f"wrote {out}")
    return 0


def cmd_optimal(args: argparse.Namespace) -> int:
    from trainer.env.task import TaskConfig
    from trainer.planning.optimal import solve

    if args.max_states < 1:
        raise CoophaulError(f"--max-states: must be >= 1, got {args.max_states}")
    load_site(args.site)  # validate first: a clear error before any search
    from rich.console import Console

    with Console(stderr=True).status(f"searching the exact optimum of {args.site} (breadth-first, up to "
                                     f"{args.max_states:,} states)..."):
        result = solve(TaskConfig(site=args.site), max_states=args.max_states)
    if args.json:
        print(json.dumps(result.as_json()))
    elif result.exact:
        print(f"{result.site}: optimal {result.optimal_steps} steps (exact, {result.states_explored} states, "
              f"{result.seconds:.1f} s)")
    else:
        print(f"{result.site}: exact search out of reach: more than --max-states {args.max_states:,} states "
              f"({result.states_explored:,} explored); lower bound {result.lower_bound} steps")
    return 0


def cmd_baselines(args: argparse.Namespace) -> int:
    from trainer.baselines.report import baseline_report

    if args.episodes < 1:
        raise CoophaulError(f"--episodes: must be >= 1, got {args.episodes}")
    load_site(args.site)
    report = baseline_report(args.site, random_episodes=args.episodes)
    if args.json:
        print(json.dumps(report))
        return 0
    opt = report["optimal_steps"]
    print(f"{report['site']}: optimum {opt if opt else '>= ' + str(report['lower_bound'])} steps "
          f"(test limit {report['test_step_limit']})")
    for name, b in report["baselines"].items():
        steps = b["test_steps"] if b["test_steps"] is not None else "did not finish"
        ratio = f"  ({b['vs_optimal']:.2f}x optimum)" if b["vs_optimal"] else ""
        print(f"  {name:14s} {steps}{ratio}  finish rate {b['finish_rate']:.0%} of {b['episodes']}")
    return 0
