"""``coophaul export RUN_DIR --out BUNDLE --key KEY``: one swarm of a run as a signed bundle for the trucks."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from onboard.errors import CoophaulError
from tools.cli import COMMANDS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help=COMMANDS["export"],
        # --key is required, but checked in cmd_export so that a missing one says how to make a key pair
        usage="%(prog)s [-h] --out BUNDLE --key KEYFILE [--swarm auto|INDEX] [--json] RUN_DIR",
        description="Export one swarm of a training run: truck_<id>.onnx per truck (input obs "
        "[batch, obs_dim] float32, output probs [batch, n_actions], softmax inside; metadata: observation "
        "layout, action names, site and its sha256, config digest, code version, truck id, swarm seed), "
        "manifest.json (every file's sha256 and what the bundle is for) and manifest.sig (Ed25519 over the "
        "manifest). Trucks install a bundle only if it verifies with their signing.pub.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory written by `coophaul train`")
    p.add_argument("--out", type=Path, required=True, metavar="BUNDLE",
                   help="bundle directory to create (new or empty)")
    p.add_argument("--swarm", default="auto", metavar="auto|INDEX",
                   help="which swarm: auto (default) = the finished swarm with the fewest test steps, else swarm 0")
    p.add_argument("--key", type=Path, metavar="KEYFILE",
                   help="(required) signing.key to sign with; make a key pair with `coophaul keys new --out DIR`")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    if args.key is None:
        raise CoophaulError("--key: a bundle must be signed; create a key pair with `coophaul keys new --out DIR` "
                            "and pass --key DIR/signing.key")
    from rich.console import Console

    from tools.commands.keys import load_signing_key

    key = load_signing_key(args.key)  # before the slow imports (torch): a bad key or path fails at once
    if not (args.run_dir / "run.json").is_file():
        what = "no such run directory" if not args.run_dir.is_dir() else "no run.json (not a run directory)"
        raise CoophaulError(f"{args.run_dir}: {what}")
    console = Console(stderr=True)
    with console.status("loading the run...") as status:
        from trainer.export import write_bundle

        result = write_bundle(args.run_dir, args.out, key, args.swarm, progress=status.update)
    if args.json:
        print(json.dumps(result.as_json()))
    else:
        print(f"swarm {result.swarm} (seed {result.seed}): {result.reason}")
        print(f"wrote {result.out}: {', '.join(result.files)} (bundle {result.bundle_id})")
    return 0
