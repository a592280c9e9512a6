"""``coophaul bench env|train|onboard|sim``: benchmarks that print JSON (figures go in BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from onboard.control.drive_profile import check_speedup
from onboard.errors import CoophaulError
from onboard.runtime.realtime import check_priority
from tools.cli import COMMANDS, stop_on_signals

REPO = Path(__file__).resolve().parents[2]
ONBOARD_VENV = ".venv-onboard"  # the Makefile's: the truck's install that make test and make bench-onboard build

SUITES = ("env", "train", "onboard", "sim")


_DEFAULTS: dict[str, object] = {}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help=COMMANDS["bench"],
        description="Benchmarks, each measured against its baseline in the same run. env: agent-steps/s of the "
        "vectorized environment at B = 1, 64, 1024, 4096 against the PettingZoo wrapper stepping one environment "
        "at a time. train: seconds per training iteration for 1 and 64 batched swarms, and one swarm trained to "
        "the default budget. onboard: the truck runtime's tick (the inputs fed in, then the command: filters, "
        "behaviours, pure pursuit, safety check; the decision excluded) and its decision (observation + ONNX actor + "
        "capacity hold), p50/p99 over --decisions back to back and --paced one control period apart, and the "
        "bytecodes each executes (a load-independent figure); its 50 Hz loop jitter and resident memory measured in "
        "real runtime processes of a SIL left running --jitter-seconds (with --onboard-python, in a truck's "
        "install); and with --fuzz the "
        "link decoders and the bundle loader under fuzzing. sim: one SIL test task per link (wall time, decision "
        "steps, vetoes).",
    )
    p.add_argument("suite", nargs="?", default="env", help=f"which benchmark ({', '.join(SUITES)}; default env)")
    p.add_argument("--site", default="default", help="site to benchmark on")
    p.add_argument("--seconds", type=float, default=2.0, help="seconds per measured point")
    p.add_argument("--config", default="maximum-fee0", help="training config for the train benchmark")
    p.add_argument("--quick", action="store_true", help="train: skip the full one-swarm training run")
    p.add_argument("--decisions", type=int, default=10_000,
                   help="onboard: ticks and decisions to time back to back (default 10000)")
    p.add_argument("--paced", type=int, default=300, metavar="N",
                   help="onboard: ticks and decisions to time one control period apart, as the runtime's loop "
                   "takes them (default 300; 0: none)")
    p.add_argument("--jitter-seconds", type=float, default=30.0, help="onboard: seconds of loop to measure")
    p.add_argument("--link", choices=("can", "mavlink"), help="onboard: the SIL's link (default mavlink); "
                   "sim: only this link (default both)")
    p.add_argument("--fuzz", action="store_true", help="onboard: also fuzz the link decoders and the bundle loader")
    p.add_argument("--onboard-python", metavar="PY",
                   help="onboard: time the tick and the decision in a truck's install, PY its python "
                   "(tools/setup.sh --onboard), and run the jitter SIL's runtimes there. Default: this checkout's "
                   f"{ONBOARD_VENV}/bin/python where it exists (make test and make "
                   "bench-onboard build it; make bench-onboard rebuilds it first when the code has changed), else "
                   "none; 'none': this checkout's code only")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="onboard: the jitter SIL's runtimes with their loops at SCHED_FIFO priority N (coophaul "
                   "onboard --rt-priority; default: the runtime's own, real-time where the process may; 0: the "
                   "normal scheduler)")
    p.add_argument("--bundle", type=Path, help="sim: the bundle to drive with (default: a random-weight actor)")
    p.add_argument("--pub", type=Path, help="sim: the bundle's signing.pub")
    p.add_argument("--speedup", type=float, default=6.0, help="sim: drive profile speed-up (default 6)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.set_defaults(func=cmd_bench)
    _DEFAULTS.update({dest: p.get_default(dest) for dest in OPTION_SUITES})


# the suites each option is for (not --site and --json: every suite's); one given to another suite is refused
OPTION_SUITES = {"seconds": ("env",), "config": ("train",), "quick": ("train",), "decisions": ("onboard",),
                 "paced": ("onboard",), "jitter_seconds": ("onboard",), "fuzz": ("onboard",),
                 "onboard_python": ("onboard",), "rt_priority": ("onboard",),
                 "link": ("onboard", "sim"), "bundle": ("sim",), "pub": ("sim",), "speedup": ("sim",)}


def onboard_python(given: str | None) -> str | None:
    """``--onboard-python``: as given, None for 'none', and when not given this checkout's truck install if built."""
    if given is not None:
        return None if given == "none" else given
    default = REPO / ONBOARD_VENV / "bin" / "python"
    return str(default) if default.exists() else None


def cmd_bench(args: argparse.Namespace) -> int:
    if args.suite not in SUITES:
        raise CoophaulError(f"suite: unknown benchmark {args.suite!r} (have: {', '.join(SUITES)})")
    for dest, suites in OPTION_SUITES.items():
        if args.suite not in suites and getattr(args, dest) != _DEFAULTS[dest]:
            raise CoophaulError(f"--{dest.replace('_', '-')}: only for bench {' and '.join(suites)}, "
                                f"not {args.suite} (it would be ignored)")
    for name, value in (("--seconds", args.seconds), ("--jitter-seconds", args.jitter_seconds)):
        if not (math.isfinite(value) and value > 0):
            raise CoophaulError(f"{name}: must be a finite number > 0, got {value}")
    if args.decisions < 1:
        raise CoophaulError(f"--decisions: must be >= 1, got {args.decisions}")
    if args.paced < 0:
        raise CoophaulError(f"--paced: must be >= 0, got {args.paced}")
    check_speedup(args.speedup)
    if args.rt_priority is not None:
        check_priority(args.rt_priority)
    if args.suite == "onboard":
        args.onboard_python = onboard_python(args.onboard_python)
    stop_on_signals()  # a SIGTERM unwinds through the SILs' and the temporary directories' clean-up
    from rich.console import Console

    console = Console(stderr=True)
    with console.status(f"benchmarking {args.suite}...") as status:
        if args.suite in ("onboard", "sim"):
            from tools.bench import onboard_bench

            if args.suite == "onboard":
                result = onboard_bench.run(site=args.site, decisions=args.decisions,
                                           jitter_seconds=args.jitter_seconds, link=args.link or "mavlink",
                                           with_fuzz=args.fuzz, progress=status.update, paced=args.paced,
                                           onboard_python=args.onboard_python,
                                           rt_priority=args.rt_priority)
            else:
                result = onboard_bench.run_sim(args.bundle, args.pub, (args.link,) if args.link else ("can", "mavlink"),
                                               speedup=args.speedup, site=args.site, progress=status.update)
        elif args.suite == "env":
            from tools.bench import env_bench

            result = env_bench.run(site=args.site, seconds=args.seconds)
        else:
            from tools.bench import train_bench

            result = train_bench.run(config=args.config, full=not args.quick)
    if args.json or args.suite != "env":
        print(json.dumps(result, indent=None if args.json else 2))
    else:
        for b, r in result["agent_steps_per_s"].items():
            print(f"  B={b:>5}: {r / 1e6:8.3f} M agent-steps/s")
        print(f"  PettingZoo, one env: {result['pettingzoo_agent_steps_per_s'] / 1e3:.1f} k agent-steps/s")
        print(f"  speedup at B=4096: {result['speedup_4096']}x")
    return 0
