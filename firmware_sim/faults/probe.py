"""Probes behind the campaign's findings, for whoever fixes them: a lockstep row with its fault on one path only,
or with the peer tracker's settings changed for the run, and the CAN counter check under replays.

    python -m firmware_sim.faults.probe --bundle B --pub P --row latency-50 --seeds 4 --only peer
    python -m firmware_sim.faults.probe --bundle B --pub P --row loss-30 --only firmware,command
    python -m firmware_sim.faults.probe --bundle B --pub P --row loss-30 --tracker accel_sigma_mps2=18
    python -m firmware_sim.faults.probe --bundle B --pub P --row latency-150 --safety reaction_s=0.36
    python -m firmware_sim.faults.probe --bundle B --pub P --row latency-150 --speedup 1 --timeout 720
    python -m firmware_sim.faults.probe --replay-check

``--tracker`` replaces :class:`onboard.estimation.filters.PeerTrackerConfig` fields in every runtime of the run,
``--safety`` :class:`onboard.control.safety.SafetyConfig` fields (what-ifs, never settings the runtime offers);
``--speedup`` runs the row at another drive speed-up (1: the RC truck's own speeds and accelerations, with the
row's delays unchanged in seconds). Prints one JSON line per row.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import random
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from firmware_sim.faults.lockstep_faults import FaultWire, run_row_lockstep
from firmware_sim.faults.rows import BY_NAME, FaultRow
from firmware_sim.lockstep import FIRMWARE
from onboard.contract.messages import Message

PATHS = ("peer", "firmware", "command")


class OnePathWire(FaultWire):
    """The row's fault on some paths only: the peers' states, the firmware's reports, the runtime's commands."""

    paths: frozenset[str] = frozenset({"peer"})

    def _carry(self, to: int, stream: tuple[int, int], msg: Message, now: float, crossings: int) -> None:
        kind = "command" if to < 0 else "firmware" if stream[0] == FIRMWARE else "peer"
        if kind in self.paths:
            super()._carry(to, stream, msg, now, crossings)
            return
        row, self.row = self.row, BY_NAME["baseline"]
        try:
            super()._carry(to, stream, msg, now, crossings)
        finally:
            self.row = row


def replay_check(frames: int = 10_000, replays_per_frame: int = 9, seed: int = 0) -> dict[str, int]:
    """One CAN id's genuine frames, each followed by replays of its last 64, through the receiver's counter check."""
    from onboard.links.can_codec import COUNTER_MODULO, DEFAULT_MAX_COUNTER_DELTA
    from onboard.links.e2e import SequenceCheck
    from onboard.links.errors import LinkDecodeError

    rng, check, seen = random.Random(seed), SequenceCheck(COUNTER_MODULO, DEFAULT_MAX_COUNTER_DELTA), []
    out = {"genuine_accepted": 0, "genuine_refused": 0, "replays_accepted": 0, "replays_refused": 0}
    for k in range(frames):
        t, counter = 0.1 * k, (k + 1) % COUNTER_MODULO
        for value, kind in [(counter, "genuine"), *((None, "replays") for _ in range(replays_per_frame))]:
            c = counter if value is not None else rng.choice(seen)
            try:
                check.check("id", c, t, 1.0)
                out[f"{kind}_accepted"] += 1
            except LinkDecodeError:
                out[f"{kind}_refused"] += 1
            if value is not None:
                seen = [*seen, c][-64:]
    return out


def _fields(text: str) -> dict[str, float]:
    """``FIELD=VALUE,...`` as a dict of floats."""
    return {k.strip(): float(v) for k, v in (kv.split("=", 1) for kv in text.split(","))}


def _override_config(cls: type, config_cls: type, param: str, changes: dict[str, float]) -> None:
    """Make every ``cls(...)`` of this process take its ``param`` config (or the default one) with ``changes``:
    a what-if for the whole run, from outside the runtime's code."""
    plain = cls.__init__  # type: ignore[misc]
    names = list(inspect.signature(plain).parameters)
    at = names.index(param) - 1  # its place among the positional arguments after self

    def changed(self: object, *args: Any, **kw: Any) -> None:
        if len(args) > at:
            args = (*args[:at], dataclasses.replace(args[at] or config_cls(), **changes), *args[at + 1:])
        else:
            kw[param] = dataclasses.replace(kw.get(param) or config_cls(), **changes)
        plain(self, *args, **kw)

    cls.__init__ = changed  # type: ignore[misc]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_sim.faults.probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=Path)
    p.add_argument("--pub", type=Path)
    p.add_argument("--row", choices=sorted(BY_NAME), default="loss-30")
    p.add_argument("--seeds", type=int, default=6)
    p.add_argument("--only", metavar="PATH,...", help=f"the fault on these paths only (of {', '.join(PATHS)})")
    p.add_argument("--tracker", metavar="FIELD=VALUE,...", help="PeerTrackerConfig fields for every runtime")
    p.add_argument("--safety", metavar="FIELD=VALUE,...", help="SafetyConfig fields for every runtime")
    p.add_argument("--speedup", type=float, default=6.0, help="drive profile speed-up (default 6)")
    p.add_argument("--timeout", type=float, default=120.0, help="simulated seconds a run may take (default 120)")
    p.add_argument("--replay-check", action="store_true", help="only the CAN counter check under replays")
    args = p.parse_args(argv)
    if args.replay_check:
        print(json.dumps(replay_check()))
        return 0
    if args.bundle is None or args.pub is None:
        p.error("--bundle and --pub are needed for a row")
    only = frozenset(x.strip() for x in args.only.split(",")) if args.only else None
    if only is not None and not only <= set(PATHS):
        p.error(f"--only: paths are {', '.join(PATHS)}, got {args.only!r}")
    import onboard.estimation.filters as est
    from firmware_sim.lockstep import bundle_actors
    from onboard.contract.site import load_site

    if args.tracker:
        _override_config(est.PeerTracker, est.PeerTrackerConfig, "config", _fields(args.tracker))
    if args.safety:
        import onboard.control.safety as saf

        _override_config(saf.SafetyLayer, saf.SafetyConfig, "config", _fields(args.safety))
    site = load_site("default")
    actors = bundle_actors(args.bundle, site, args.pub)
    row: FaultRow = BY_NAME[args.row]
    runs = []
    wire_class = type("SomePaths", (OnePathWire,), {"paths": only}) if only else FaultWire
    for seed in range(args.seeds):
        runs.append(run_row_lockstep(site, actors, row, seed, wire_class=wire_class, speedup=args.speedup,
                                     timeout_s=args.timeout))
    print(json.dumps({"row": row.name, "only": args.only, "tracker": args.tracker,
                      "safety": args.safety, "speedup": args.speedup,
                      "finished": sum(r.finished for r in runs), "runs": len(runs),
                      "collisions": [r.collisions for r in runs], "min_distance_m": [r.min_distance_m for r in runs],
                      "brake_s": [r.brake_s for r in runs], "drive_on_m": [r.drive_on_m for r in runs],
                      "lost": [r.lost for r in runs], "double": [r.double for r in runs]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
