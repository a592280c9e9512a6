"""``coophaul bench env|...``: benchmarks that print JSON (figures go in BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json

from onboard.errors import CoophaulError

SUITES = ("env",)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="run a benchmark and print its figures",
        description="Benchmarks. env: agent-steps/s of the vectorized environment at B = 1, 64, 1024, 4096 "
        "against the PettingZoo wrapper stepping one environment at a time, measured in one run.",
    )
    p.add_argument("suite", nargs="?", default="env", help=f"which benchmark ({', '.join(SUITES)}; default env)")
    p.add_argument("--site", default="default", help="site to benchmark on")
    p.add_argument("--seconds", type=float, default=2.0, help="seconds per measured point")
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.suite not in SUITES:
        raise CoophaulError(f"suite: unknown benchmark {args.suite!r} (have: {', '.join(SUITES)})")
    from rich.console import Console

    console = Console(stderr=True)
    with console.status(f"benchmarking {args.suite} ({args.seconds:g} s per point)..."):
        from tools.bench import env_bench

        result = env_bench.run(site=args.site, seconds=args.seconds)
    if args.json:
        print(json.dumps(result))
    else:
        for b, r in result["agent_steps_per_s"].items():
            print(f"  B={b:>5}: {r / 1e6:8.3f} M agent-steps/s")
        print(f"  PettingZoo, one env: {result['pettingzoo_agent_steps_per_s'] / 1e3:.1f} k agent-steps/s")
        print(f"  speedup at B=4096: {result['speedup_4096']}x")
    return 0
