"""``coophaul train --config NAME|FILE --seeds N --out DIR``: train N independent swarms at once."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from urllib.parse import urlsplit

import yaml

from onboard.errors import CoophaulError
from tools.cli import COMMANDS, check_dir_path


def parse_overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise CoophaulError(f"--set {pair!r}: expected FIELD=VALUE")
        key, value = pair.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def check_dask_address(address: str | None) -> None:
    """Refuse a malformed ``--dask`` address before anything is created (reachability is checked on connect)."""
    if address is None or address == "local":
        return
    parts = urlsplit(address)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "tcp" or not parts.hostname or port is None or parts.path not in ("", "/"):
        raise CoophaulError(f"--dask: expected tcp://HOST:PORT or 'local', got {address!r}")


# what a run directory holds (``groups/``: a --dask run's group runs); one of them there means --out holds a run
RUN_FILES = ("run.json", "checkpoint.pt", "actors.pt", "actors_last.pt", "metrics.csv", "results.json", "groups")


def is_run(out: Path) -> bool:
    """``out`` holds a coophaul run: its run.json (written first), or a --dask group's."""
    return (out / "run.json").is_file() or any((out / "groups").glob("*/run.json"))


def check_out(out: Path, resume: bool, force: bool) -> list[str]:
    """Refuse an ``--out`` that holds a run unless ``--resume`` continues it or ``--force`` replaces it, and one
    that holds anything else whatever the options (--force never deletes what is not a run); returns the run
    files there (for --force to remove)."""
    if resume and force:
        raise CoophaulError("--force: replaces the run in --out, --resume continues it; pass one of them")
    if out.is_dir() and any(out.iterdir()) and not is_run(out):
        raise CoophaulError(f"--out: {str(out)!r} already exists and is not an empty directory, nor a coophaul run "
                            "(no run.json); choose a new --out")
    held = [name for name in RUN_FILES if (out / name).exists()]
    if held and not (resume or force):
        raise CoophaulError(f"--out: {str(out)!r} already holds a run ({', '.join(held)}); pass --resume to "
                            "continue it or --force to replace it")
    return held


def has_checkpoint(out: Path) -> bool:
    """A checkpoint to resume from: the run's own, or a --dask group's."""
    return (out / "checkpoint.pt").is_file() or any((out / "groups").glob("*/checkpoint.pt"))


def check_resume_backend(out: Path, dask: bool) -> None:
    """Refuse a ``--resume`` that would mix the two ways of training in one run directory: a --dask run keeps its
    checkpoints in ``groups/<k>/``, an in-process run in ``checkpoint.pt``; neither reads the other's."""
    if not dask and (out / "groups").is_dir():
        raise CoophaulError(f"--resume: {str(out)!r} was trained with --dask (its checkpoints are in groups/); pass "
                            "--dask local or --dask tcp://HOST:PORT to continue it, or --force to replace it")
    if dask and (out / "checkpoint.pt").is_file():
        raise CoophaulError(f"--resume: {str(out)!r} was trained without --dask (checkpoint.pt); continue it "
                            "without --dask, or pass --force to replace it")


def register(sub: argparse._SubParsersAction) -> None:
    from trainer.config import named_configs

    p = sub.add_parser(
        "train",
        help=COMMANDS["train"],
        description="Train N independent swarms (one per seed) in the same tensors. Writes RUN_DIR/run.json, "
        "metrics.csv (a row per swarm per test evaluation), checkpoint.pt (atomic; --resume continues it), "
        "actors.pt and results.json. A RUN_DIR that already holds a run is refused unless --resume continues it "
        "or --force replaces it; a non-empty directory that is not a run is always refused. Named configs: "
        + ", ".join(named_configs()) + ".",
    )
    p.add_argument("--config", default="maximum-fee0", help="named config or YAML file (default: maximum-fee0)")
    p.add_argument("--seeds", type=int, default=1, help="number of swarms, seeds SEED_BASE.. (default 1)")
    p.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a config field")
    p.add_argument("--resume", action="store_true",
                   help="continue from RUN_DIR/checkpoint.pt (from the beginning if there is none yet)")
    p.add_argument("--force", action="store_true", help="replace a run already in RUN_DIR (its files are removed)")
    p.add_argument("--dask", metavar="ADDRESS", help="run on a Dask cluster: tcp://HOST:8786 or 'local'")
    p.add_argument("--workers", type=int, help="swarm groups to split the seeds into, with --dask (default 2)")
    p.add_argument("--tensorboard", type=Path, metavar="DIR", help="also log scalars to TensorBoard in DIR")
    p.add_argument("--quiet", action="store_true", help="no live progress display")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from trainer.config import load_config

    if args.seeds < 1:
        raise CoophaulError(f"--seeds: must be >= 1, got {args.seeds}")
    if args.seed_base < 0:
        raise CoophaulError(f"--seed-base: must be >= 0, got {args.seed_base}")
    if args.workers is not None and args.dask is None:
        raise CoophaulError(f"--workers: only with --dask (without it the swarms train in this process), "
                            f"got {args.workers}")
    if args.workers is not None and args.workers < 1:
        raise CoophaulError(f"--workers: must be >= 1, got {args.workers}")
    if args.tensorboard is not None and args.dask is not None:
        raise CoophaulError("--tensorboard: not with --dask (the swarms train in the workers' processes); train "
                            "without --dask to log to TensorBoard")
    check_dir_path(args.out, "--out")
    check_dask_address(args.dask)
    held = check_out(args.out, args.resume, args.force)
    if args.resume:
        check_resume_backend(args.out, dask=args.dask is not None)
    cfg = load_config(args.config, **parse_overrides(args.set))
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    if args.resume and not has_checkpoint(args.out):
        print(f"coophaul train: --resume: no checkpoint in {args.out}; starting from the beginning", file=sys.stderr)
    if args.force:
        for name in held:  # the old run goes first: a kill must not leave its actors beside the new run.json
            path = args.out / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    if args.dask:
        from trainer.distributed import train_on_dask

        def say(line: str) -> None:
            print(f"coophaul train: {line}", file=sys.stderr, flush=True)

        results = train_on_dask(cfg, seeds, args.out, args.dask, groups=args.workers or 2, resume=args.resume,
                                say=None if args.quiet else say)
    else:
        from trainer.train import SwarmTrainer

        trainer = SwarmTrainer(cfg, seeds, args.out, quiet=args.quiet, tensorboard=args.tensorboard)
        results = trainer.run(resume=args.resume)
    if args.json:
        print(json.dumps(results))
    else:
        done = [s for s in results["swarms"] if s["finished"]]
        print(f"{len(done)}/{len(results['swarms'])} swarms finished the test task; run in {args.out}")
        for s in results["swarms"]:
            print(f"  seed {s['seed']}: " + (f"{s['test_steps']} steps (score {s['test_score']})"
                                             if s["finished"] else "did not finish"))
    return 0
