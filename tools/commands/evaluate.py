"""``coophaul evaluate RUN_DIR [--backend torch|onnx] --json``: test-task scores of every swarm."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from onboard.errors import CoophaulError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score a run's swarms on the test task",
        description="Run each swarm's actors greedily on the test task (200-step limit, the site's fixed start) "
        "plus seeded random starts, and compare with the exact optimum. --backend onnx scores an exported "
        "bundle through onnxruntime instead of the torch actors.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--backend", choices=("torch", "onnx"), default="torch")
    p.add_argument("--bundle", type=Path, help="bundle directory (for --backend onnx)")
    p.add_argument("--random-starts", type=int, default=8, help="extra test episodes from random starts")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.random_starts < 0:
        raise CoophaulError(f"--random-starts: must be >= 0, got {args.random_starts}")
    if args.bundle is not None and args.backend != "onnx":
        raise CoophaulError(f"--bundle: only with --backend onnx (the {args.backend} backend scores the run's "
                            f"actors), got {str(args.bundle)!r}")
    from trainer.evaluate import evaluate_run

    report = evaluate_run(args.run_dir, args.backend, args.bundle, args.random_starts)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{report['site']} ({report['backend']}): optimum {report['optimal_steps']} steps; "
          f"finish rate {report['finish_rate']:.0%}; median {report['median_test_steps']} steps "
          f"({report['median_vs_optimal']}x optimum)")
    for s in report["swarms"]:
        print(f"  seed {s['seed']}: " + (f"{s['test_steps']} steps" if s["finished"] else "did not finish"))
    return 0
