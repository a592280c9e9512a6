"""``coophaul site list | optimal|show|validate|baselines SITE``: checks, a picture, the optimum or its bounds."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from onboard.contract.site import SHIPPED, load_site
from onboard.errors import CoophaulError
from tools.cli import COMMANDS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "site",
        help=COMMANDS["site"],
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
        help="fewest steps to finish the test task: exact search, or CP-SAT bounds beyond it",
        description="Breadth-first search over the joint state of all trucks for the fewest steps that "
        "finish the test task. Where the state space is larger than --max-states, a centralised CP-SAT "
        "planner (a time-expanded model of the same rules, hinted with the best rule's plan) gives a proven "
        "lower bound and the best plan it finds within --time-limit, with their gap; its plan is replayed "
        'through the environment as a check ("replayed"). --json: method bfs|cp-sat, lower_bound, '
        "upper_bound, gap, the rules' steps and the plan.",
    )
    o.add_argument("site", metavar="SITE")
    o.add_argument("--max-states", type=int, default=4_000_000, help="give up exact search past this many states")
    o.add_argument("--time-limit", type=float, default=120.0, metavar="S",
                   help="seconds for CP-SAT beyond exact search (default: 120)")
    o.add_argument("--workers", type=int, default=None,
                   help="CP-SAT search workers (default: the CPU count, at most 8)")
    o.add_argument("--record", action="store_true",
                   help="keep the result as the site's recorded limit (coophaul site list; a shipped site's "
                   "hardness test reads it)")
    o.add_argument("--json", action="store_true")
    o.set_defaults(func=cmd_optimal)

    li = actions.add_parser(
        "list",
        help="every shipped site: trucks, cells, rules, the optimum or its bounds, hard or not",
        description="Every shipped site with its trucks, cells, every rule's test steps, the best rule, "
        "the recorded optimum (bfs) or bounds (cp-sat), and whether it is hard: the best rule needs at least "
        "1.15x the optimum or the planner's best plan ('not shown': not so, but at least 1.15x the lower "
        "bound, so the bounds leave it open; '?': no limit recorded, see coophaul site optimal --record).",
    )
    li.add_argument("--json", action="store_true")
    li.set_defaults(func=cmd_list)

    b = actions.add_parser(
        "baselines", help="random, shortest-path and greedy dispatcher test steps next to the optimum"
    )
    b.add_argument("site", metavar="SITE")
    b.add_argument("--episodes", type=int, default=64, help="episodes for the random baseline")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_baselines)


def _world_refuses(site: object) -> str | None:
    """Why the physical world (firmware_sim, coophaul sim) cannot run ``site`` though training can, or None."""
    from onboard.control.drive_profile import DriveProfile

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
    if args.max_states < 1:
        raise CoophaulError(f"--max-states: must be >= 1, got {args.max_states}")
    if not args.time_limit > 0:
        raise CoophaulError(f"--time-limit: must be > 0 seconds, got {args.time_limit}")
    if args.workers is not None and args.workers < 1:
        raise CoophaulError(f"--workers: must be >= 1, got {args.workers}")
    load_site(args.site)  # validate first: a clear error before any search
    from rich.console import Console

    from trainer.planning.bounds import site_limit

    console = Console(stderr=True)
    with console.status(f"{args.site}: ...") as live:
        def status(text: str) -> None:
            live.update(f"{args.site}: {text}")

        def progress(event: dict) -> None:
            console.log(f"CP-SAT {event['seconds']:7.1f} s  lower bound {event['lower_bound']}  "
                        f"best plan {event['upper_bound']}")

        result = site_limit(args.site, max_states=args.max_states, time_limit_s=args.time_limit,
                            workers=args.workers, progress=progress, status=status)
    if args.record:
        from trainer.planning.suite import record_limit

        record_limit(result)
    if args.json:
        print(json.dumps(result))
        return 0
    rules = ", ".join(f"{k} {v if v else 'did not finish'}" for k, v in result["rules"].items())
    if result["method"] == "bfs":
        print(f"{result['site']}: optimal {result['optimal_steps']} steps (exact, breadth-first search, "
              f"{result['states_explored']:,} states, {result['seconds']:.1f} s); rules: {rules}")
    else:
        upper = result["upper_bound"]
        gap = f", gap {result['gap']:.1%}" if result["gap"] is not None else ""
        check = {True: "replayed: ok", False: "replay FAILED", None: "no plan"}[result["replayed"]]
        print(f"{result['site']}: exact search out of reach: more than --max-states {args.max_states:,} states "
              f"({result['bfs_states_explored']:,} explored); CP-SAT {result['status']}: lower bound "
              f"{result['lower_bound']}, best plan "
              f"{upper if upper else 'none'} steps{gap} ({result['seconds']:.1f} s, {result['workers']} workers, "
              f"{check}); rules: {rules}")
    if result.get("replayed") is False:
        raise CoophaulError(f"{args.site}: the CP-SAT plan did not replay in the environment in its steps")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from rich.console import Console

    from trainer.planning.suite import load_limits, site_row

    limits = load_limits()
    rows = []
    with Console(stderr=True).status("running every rule on every shipped site...") as live:
        for name in SHIPPED:
            live.update(f"running the rules on {name}...")
            rows.append(site_row(name, limits))
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'site':15s} {'trucks':>6s} {'cells':>5s}  {'best rule':17s} {'optimum / bounds':22s} {'ratio':>6s}  hard")
    for r in rows:
        best = f"{r['best_rule']} {r['best_rule_steps']}" if r["best_rule"] else "none finishes"
        if r["method"] is None:
            limit = "not recorded"
        elif r["exact"]:
            limit = f"{r['upper_bound']} ({r['method']})"
        else:
            limit = f"{r['lower_bound']}-{r['upper_bound']} ({r['method']})"
        ratio = f"{r['ratio_best_rule']:.2f}" if r["ratio_best_rule"] else "-"
        hard = "?" if r["hard"] is None else "yes" if r["hard"] else "not shown" if r["undecided"] else "no"
        print(f"{r['site']:15s} {r['trucks']:6d} {r['cells']:5d}  {best:17s} {limit:22s} {ratio:>6s}  {hard}")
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
