"""``coophaul evaluate RUN_DIR [--backend torch|onnx] --json``: test-task scores of every swarm."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from onboard.errors import CoophaulError
from tools.cli import COMMANDS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help=COMMANDS["evaluate"],
        description="Run each swarm's actors greedily on the test task (200-step limit, the site's fixed start) "
        "plus seeded random starts, and compare with the exact optimum. --backend onnx scores an exported "
        "bundle through onnxruntime instead of the torch actors; the bundle is refused if its files do not "
        "match its manifest or it was exported from another run.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--backend", choices=("torch", "onnx"), default="torch",
                   help="torch: the run's actors (default); onnx: an exported bundle of the run (needs --bundle)")
    p.add_argument("--bundle", type=Path, help="bundle directory (for --backend onnx)")
    p.add_argument("--pub", type=Path, metavar="KEY",
                   help="signing.pub: also verify the bundle's signature, as `coophaul flash` does")
    p.add_argument("--random-starts", type=int, default=8, metavar="N",
                   help="extra test episodes per swarm from seeded random starts (default 8): their finish rate "
                   "is shown per swarm; the score is the fixed start's")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.random_starts < 0:
        raise CoophaulError(f"--random-starts: must be >= 0, got {args.random_starts}")
    for option, value in (("--bundle", args.bundle), ("--pub", args.pub)):
        if value is not None and args.backend != "onnx":
            raise CoophaulError(f"{option}: only with --backend onnx (the {args.backend} backend scores the run's "
                                f"actors), got {str(value)!r}")
    from onboard.bundle import load_public_key

    key = load_public_key(args.pub) if args.pub is not None else None  # before the slow imports (torch)
    from rich.console import Console

    from trainer.evaluate import evaluate_run

    with Console(stderr=True).status("evaluating...") as status:  # a spinner on a terminal, nothing otherwise
        report = evaluate_run(args.run_dir, args.backend, args.bundle, args.random_starts, key,
                              progress=status.update)
    if args.json:
        print(json.dumps(report))
        return 0
    median = (f"median {report['median_test_steps']} steps ({report['median_vs_optimal']}x optimum)"
              if report["median_test_steps"] is not None else "no swarm finished")
    print(f"{report['site']} ({report['backend']}): optimum {report['optimal_steps']} steps; "
          f"finish rate {report['finish_rate']:.0%}; {median}")
    n = report["random_starts"]
    for s in report["swarms"]:
        rate = s["random_start_finish_rate"]
        starts = f"; {round(rate * n)}/{n} random starts finished" if rate is not None else ""
        print(f"  seed {s['seed']}: " + (f"{s['test_steps']} steps" if s["finished"] else "did not finish") + starts)
    return 0
