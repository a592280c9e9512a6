"""The process that puts one fault row on a real link, in real time.

``python -m firmware_sim.faults.tap can --upstream PTY --truck I ...`` sits between the slcan hub and one truck
runtime: it opens the hub's port ``PTY`` as the runtime would, makes a pty of its own for the runtime, and relays
slcan lines both ways, losing or delaying frames, cutting the firmware's or the peer's frames, or writing bad and
replayed frames into the runtime's pty.

``python -m firmware_sim.faults.tap mavlink --trucks N --world-offset W --offsets O0,O1,... --key K ...`` is a UDP
relay on 127.0.0.1 for a MAVLink fleet whose runtime ``i`` runs with ``--port-offset Oi`` and the world with ``W``:
it binds every port runtime ``i`` sends to (its peers' and its firmware's, shifted by ``Oi``) and forwards each
datagram to where it was meant to go (the peer's or the firmware's real port), and the firmware's answers back.

Both print one JSON line when ready (``{"channel": ...}`` or ``{"offsets": ...}``), then one line per change of
each watched runtime's drive (``{"event": "drive", "truck": I, "t": WALL, "moving": BOOL}``, from the
DriveCommands it sends). SIGUSR1 starts the row's windowed fault (cut, silence, injection) for ``--window-s``
(0: until the tap ends); loss and latency hold from the start. SIGTERM ends the tap.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import json
import os
import random
import select
import signal
import socket
import sys
import time
import tty
from collections.abc import Callable, Sequence

INJECT_KINDS = {"inject": ("replay", "bad", "garbage", "unknown_id"), "inject_bad": ("bad", "garbage", "unknown_id"),
                "inject_replay": ("replay",)}


class Boundary:
    """The row's fault at one runtime's boundary: what it does to one message crossing it, and its window."""

    def __init__(self, kind: str, value: float, window_s: float, seed: int) -> None:
        self.kind, self.value, self.window_s = kind, value, window_s
        self.rng = random.Random(f"coophaul-tap-{kind}-{value}-{seed}")
        self.until = -1.0  # the windowed fault holds until then (monotonic); inf: until the end

    def start(self) -> None:
        self.until = time.monotonic() + self.window_s if self.window_s > 0 else float("inf")

    @property
    def active(self) -> bool:
        return time.monotonic() < self.until

    def delay(self, crossings: int = 1) -> float | None:
        """The delay (s) for a message crossing ``crossings`` boundaries, or None when it is lost."""
        total = 0.0
        for _ in range(crossings):
            if self.kind == "loss" and self.rng.random() < self.value:
                return None
            if self.kind == "latency":
                total += self.value / 1e3 * self.rng.uniform(0.5, 1.5)
        return total


class Timed:
    """Writes due at a time, each stream in order."""

    def __init__(self) -> None:
        self.heap: list[tuple[float, int, Callable[[], None]]] = []
        self.last: dict[object, float] = {}
        self.seq = itertools.count()

    def at(self, stream: object, delay: float, write: Callable[[], None]) -> None:
        if delay <= 0.0 and stream not in self.last:
            write()
            return
        due = max(time.monotonic() + delay, self.last.get(stream, 0.0))
        self.last[stream] = due
        heapq.heappush(self.heap, (due, next(self.seq), write))

    def run_due(self) -> float:
        """Do the writes that are due; the seconds until the next (1 s when none)."""
        now = time.monotonic()
        while self.heap and self.heap[0][0] <= now:
            heapq.heappop(self.heap)[2]()
        return min(1.0, self.heap[0][0] - now) if self.heap else 1.0


class DriveWatch:
    """Reports each change of a runtime's drive between moving and stopped."""

    def __init__(self, truck: int) -> None:
        self.truck = truck
        self.moving: bool | None = None

    def see(self, speed_mps: float, enable: bool) -> None:
        moving = enable and abs(speed_mps) > 1e-3
        if moving != self.moving:
            self.moving = moving
            say({"event": "drive", "truck": self.truck, "t": time.time(), "moving": moving})


def say(line: dict[str, object]) -> None:
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def _write_all(fd: int, data: bytes) -> None:
    while data:
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            select.select([], [fd], [], 0.05)
            continue
        except OSError:
            return
        data = data[n:]


# ---------------------------------------------------------------------------------------------------- CAN

def serve_can(args: argparse.Namespace) -> None:
    from onboard.contract.messages import ArmCommand
    from onboard.links.can_codec import CanEncoder
    from onboard.links.can_schema import load_schema

    schema = load_schema()
    fault = Boundary(args.kind, args.value, args.window_s, args.seed)
    up = os.open(args.upstream, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(up)
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    timed, watch, truck = Timed(), DriveWatch(args.truck), args.truck
    recent: list[bytes] = []  # frames the runtime received lately, to replay
    rng = random.Random(f"coophaul-tap-inject-{args.seed}")
    inject = itertools.cycle(INJECT_KINDS.get(args.kind, ("replay",)))
    next_inject = 0.0
    started = [False]

    def on_start(*_: object) -> None:
        started[0] = True

    signal.signal(signal.SIGUSR1, on_start)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    say({"channel": os.ttyname(slave), "pid": os.getpid()})

    def name_of(line: bytes) -> tuple[str, int] | None:
        if line[:1] != b"t" or len(line) < 5:
            return None
        try:
            found = schema.lookup(int(line[1:4], 16))
        except ValueError:
            return None
        return None if found is None else (found[0].name, found[1])

    def cut(name: str, own: int) -> bool:
        if not fault.active or own != truck:
            return False
        if args.kind == "kill_firmware":
            return name in ("DriveCommand", "ArmCommand", "FirmwareStatus", "PositionFix")
        return args.kind == "silence" and name in ("TruckStatePose", "TruckStateTask")

    def upward(line: bytes) -> None:  # from the runtime, to the bus
        found = name_of(line)
        if found is None:
            _write_all(up, line + b"\r")
            return
        name, own = found
        if name == "DriveCommand" and own == truck:
            data = bytes.fromhex(line[5:].decode())
            spec = schema.lookup(int(line[1:4], 16))[0]  # type: ignore[index]
            v = spec.dbc.decode(data, decode_choices=False, scaling=True)
            watch.see(float(v["Speed"]), bool(v["Enable"]))
        if cut(name, own):
            return
        d = fault.delay()
        if d is not None:
            timed.at("up", d, lambda: _write_all(up, line + b"\r"))

    def downward(line: bytes) -> None:  # from the bus, to the runtime
        found = name_of(line)
        if found is not None:
            if cut(found[0], found[1]):
                return
            recent.append(line)
            del recent[:-64]
        d = fault.delay() if found is not None else 0.0
        if d is not None:
            timed.at("down", d, lambda: _write_all(master, line + b"\r"))

    def injected() -> bytes:
        kind = next(inject)
        if kind == "garbage":
            return bytes(rng.choice(b"tT0123456789ABCDEFxyz") for _ in range(rng.randrange(1, 30)))
        if kind == "unknown_id":
            return b"t%03X8%s" % (rng.choice((0x7F0, 0x123, 0x00F)), os.urandom(8).hex().upper().encode())
        if not recent:
            return b"t7FF0"
        frame = rng.choice(recent)
        if kind == "bad" and len(frame) >= 7:
            flipped = "%02X" % (int(frame[5:7], 16) ^ 0x5A)
            return frame[:5] + flipped.encode() + frame[7:]
        return frame

    bufs = {up: bytearray(), master: bytearray()}
    disarmed = False
    parent = os.getppid()
    while os.getppid() == parent:  # the SIL that started it is gone: so is the tap
        if started[0]:
            started[0] = False
            fault.start()
            if args.kind == "kill_firmware" and not disarmed:
                disarmed = True  # a firmware that comes back comes back disarmed, as after a reboot
                encoder = CanEncoder(schema)
                for _ in range(3):  # counters in a row: the first may read as a jump, on which the receiver resyncs
                    for ident, data in encoder.encode(ArmCommand(truck=truck, arm=False)):
                        _write_all(up, b"t%03X%d%s\r" % (ident, len(data), data.hex().upper().encode()))
        wait = timed.run_due()
        if args.kind in INJECT_KINDS and fault.active:
            now = time.monotonic()
            if now >= next_inject:
                _write_all(master, injected() + b"\r")
                next_inject = max(next_inject + 1.0 / args.value, now - 0.01)
            wait = min(wait, max(0.0, next_inject - now))
        try:
            ready, _, _ = select.select([up, master], [], [], max(wait, 0.0))
        except InterruptedError:
            continue
        for fd in ready:
            try:
                chunk = os.read(fd, 1 << 16)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                if fd == master:
                    continue  # no runtime on our pty (yet, or any more)
                return
            buf = bufs[fd]
            buf += chunk
            if fd == up and b"\a" in buf:  # a BELL has no terminator: pass it on as it comes
                _write_all(master, b"\a" * buf.count(b"\a"))
                buf[:] = buf.replace(b"\a", b"")
            while (end := buf.find(b"\r")) >= 0:
                line = bytes(buf[:end])
                del buf[: end + 1]
                (upward if fd == master else downward)(line)


# ---------------------------------------------------------------------------------------------------- MAVLink

def serve_mavlink(args: argparse.Namespace) -> None:
    from onboard.contract.messages import ArmCommand, DriveCommand
    from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
    from onboard.links.mavlink_keys import load_key
    from onboard.links.mavlink_link import MavlinkPorts
    from onboard.links.mavlink_mapping import ONBOARD

    n = args.trucks
    offsets = [int(o) for o in args.offsets.split(",")]
    key = load_key(args.key)
    world = MavlinkPorts().shifted(args.world_offset)
    plans = [MavlinkPorts().shifted(o) for o in offsets]
    fault = Boundary(args.kind, args.value, args.window_s, args.seed)
    timed = Timed()
    watches = [DriveWatch(i) for i in range(n)]
    decoders = [MavlinkDecoder(key=key) for _ in range(n)]
    recent: list[bytes] = []
    rng = random.Random(f"coophaul-tap-inject-{args.seed}")
    inject = itertools.cycle(INJECT_KINDS.get(args.kind, ("replay",)))
    victim = args.truck
    socks: dict[socket.socket, Callable[[bytes, tuple[str, int]], None]] = {}

    def bind(port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        return s

    def send(s: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        with contextlib.suppress(OSError):  # nobody there yet, as a fleet tolerates
            s.sendto(data, addr)

    def peer_route(i: int, j: int, s: socket.socket) -> Callable[[bytes, tuple[str, int]], None]:
        def route(data: bytes, _addr: tuple[str, int]) -> None:
            if args.kind == "silence" and i == victim and fault.active:
                return
            d = fault.delay(2)
            if d is not None:
                if j == victim:
                    recent.append(data)
                    del recent[:-64]
                timed.at(("peer", i, j), d, lambda: send(s, data, ("127.0.0.1", plans[j].peer(j))))
        return route

    runtime_addr: list[tuple[str, int] | None] = [None] * n
    uplinks: list[socket.socket] = []

    def firmware_route(i: int, own: socket.socket, upl: socket.socket
                       ) -> tuple[Callable[[bytes, tuple[str, int]], None], Callable[[bytes, tuple[str, int]], None]]:
        def from_runtime(data: bytes, addr: tuple[str, int]) -> None:
            runtime_addr[i] = addr
            for pkt in MavlinkDecoder.packets(data):
                try:
                    msg = decoders[i].decode_packet(pkt, time.time())
                except Exception:
                    continue
                if isinstance(msg, DriveCommand):
                    watches[i].see(msg.speed_mps, msg.enable)
            if args.kind == "kill_firmware" and i == victim and fault.active:
                return
            d = fault.delay()
            if d is not None:
                timed.at(("fw-up", i), d, lambda: send(upl, data, ("127.0.0.1", world.firmware(i))))

        def from_firmware(data: bytes, _addr: tuple[str, int]) -> None:
            if args.kind == "kill_firmware" and i == victim and fault.active:
                return
            dest = runtime_addr[i]
            d = fault.delay()
            if dest is not None and d is not None:
                timed.at(("fw-down", i), d, lambda: send(own, data, dest))
        return from_runtime, from_firmware

    for i in range(n):
        for j in range(n):
            if j != i:
                s = bind(plans[i].peer(j))
                socks[s] = peer_route(i, j, s)
        own = bind(plans[i].firmware(i))
        upl = bind(0)
        uplinks.append(upl)
        socks[own], socks[upl] = firmware_route(i, own, upl)
    injector = bind(0)
    started = [False]
    signal.signal(signal.SIGUSR1, lambda *_: started.__setitem__(0, True))
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    say({"offsets": offsets, "pid": os.getpid()})
    next_inject = 0.0
    parent = os.getppid()
    while os.getppid() == parent:
        if started[0]:
            started[0] = False
            fault.start()
            if args.kind == "kill_firmware":
                enc = MavlinkEncoder(sysid=victim + 1, compid=ONBOARD, key=key, link_id=3)
                for _ in range(3):  # sequence numbers in a row: the first may read as a jump, on which it resyncs
                    send(uplinks[victim], enc.encode(ArmCommand(truck=victim, arm=False)),
                         ("127.0.0.1", world.firmware(victim)))
        wait = timed.run_due()
        if args.kind in INJECT_KINDS and fault.active:
            now = time.monotonic()
            if now >= next_inject:
                kind = next(inject)
                data = rng.choice(recent) if recent else b"\xfd"
                if kind == "bad" and len(data) > 14:  # the signature's last bytes changed
                    data = data[:-7] + bytes(b ^ 0x5A for b in data[-7:])
                elif kind in ("garbage", "unknown_id"):
                    data = os.urandom(rng.randrange(1, 64))
                send(injector, data, ("127.0.0.1", plans[victim].peer(victim)))
                next_inject = max(next_inject + 1.0 / args.value, now - 0.01)
            wait = min(wait, max(0.0, next_inject - now))
        try:
            ready, _, _ = select.select(list(socks), [], [], max(wait, 0.0))
        except InterruptedError:
            continue
        for s in ready:
            try:
                data, addr = s.recvfrom(1 << 16)
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                continue
            socks[s](data, addr)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m firmware_sim.faults.tap", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="link", required=True)
    for name in ("can", "mavlink"):
        q = sub.add_parser(name)
        q.add_argument("--kind", default="none")
        q.add_argument("--value", type=float, default=0.0)
        q.add_argument("--window-s", type=float, default=0.0)
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--truck", type=int, default=0, help="can: the runtime on this tap; mavlink: the victim")
    can = sub.choices["can"]
    can.add_argument("--upstream", required=True, help="the slcan hub's port for this runtime")
    mv = sub.choices["mavlink"]
    mv.add_argument("--trucks", type=int, required=True)
    mv.add_argument("--world-offset", type=int, required=True)
    mv.add_argument("--offsets", required=True, help="each runtime's --port-offset, comma-separated")
    mv.add_argument("--key", required=True, help="the fleet's MAVLink signing key file")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with contextlib.suppress(KeyboardInterrupt):
        (serve_can if args.link == "can" else serve_mavlink)(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
