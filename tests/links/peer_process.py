"""One truck in its own process, exchanging TruckState with its peers over CAN (slcan) or MAVLink (UDP).

Run by ``test_cross_process.py``; prints one JSON line and exits 0 when it heard
``--want`` states from every peer. It keeps sending for ``--linger`` seconds
after that, so a peer that started later hears enough too.

    python tests/links/peer_process.py can --channel /dev/pts/3 --truck 0 --peers 0,1
    python tests/links/peer_process.py mavlink --port-offset 23000 --truck 0 --peers 0,1 --key-hex ...
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from onboard.contract.messages import TruckState
from onboard.links.base import Link, Role


def state_of(truck: int, n: int) -> TruckState:
    """What truck ``truck`` sends the ``n``-th time; the receiver checks every field against it."""
    return TruckState(
        truck, 10.0 * truck + 0.25, -1.5 * truck, 0.1 * truck, 0.2, 100 + truck, truck % 2 == 1, False, n, truck
    )


def open_link(args: argparse.Namespace) -> Link:
    if args.link == "can":
        from onboard.links.can_link import CanLink

        return CanLink.open("slcan", args.channel, truck=args.truck, role=Role.RUNTIME)
    from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts

    ports = MavlinkPorts().shifted(args.port_offset)
    return MavlinkLink.peer(args.truck, args.peers, bytes.fromhex(args.key_hex), ports=ports)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("link", choices=["can", "mavlink"])
    ap.add_argument("--truck", type=int, required=True)
    ap.add_argument("--peers", type=lambda s: [int(x) for x in s.split(",")], required=True)
    ap.add_argument("--channel", default="")
    ap.add_argument("--port-offset", type=int, default=0)
    ap.add_argument("--key-hex", default="")
    ap.add_argument("--want", type=int, default=10)
    ap.add_argument("--linger", type=float, default=1.0)
    ap.add_argument("--timeout", type=float, default=20.0)
    args = ap.parse_args()
    others = [p for p in args.peers if p != args.truck]
    heard: dict[int, list[int]] = {p: [] for p in others}
    bad: list[str] = []
    deadline = time.monotonic() + args.timeout
    done_at: float | None = None
    n = 0
    with open_link(args) as link:
        next_send = time.monotonic()
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_send:
                link.send(state_of(args.truck, n))
                n += 1
                next_send = now + 0.02  # 50 Hz
            msg = link.recv(max(0.0, next_send - time.monotonic()))
            if isinstance(msg, TruckState) and msg.truck in heard:
                if not _close(msg, state_of(msg.truck, msg.delivered)):
                    bad.append(repr(msg))
                heard[msg.truck].append(msg.delivered)
            if done_at is None and all(len(v) >= args.want for v in heard.values()):
                done_at = time.monotonic()
            if done_at is not None and time.monotonic() - done_at >= args.linger:
                break
        stats = link.stats.as_dict()
    ok = done_at is not None and not bad
    in_order = all(v == sorted(v) for v in heard.values())
    report = {"truck": args.truck, "sent": n, "heard": {str(p): len(v) for p, v in heard.items()}}
    report.update({"in_order": in_order, "bad": bad[:3], "stats": stats, "ok": ok})
    print(json.dumps(report), flush=True)
    return 0 if ok else 1


def _close(a: TruckState, b: TruckState, tol: float = 2e-3) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, float) and not isinstance(x, bool):
            if abs(x - y) > tol:
                return False
        elif x != y:
            return False
    return True


if __name__ == "__main__":
    sys.exit(main())
