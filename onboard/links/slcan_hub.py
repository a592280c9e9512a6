"""A software CAN bus for processes: N pseudo-terminals speaking slcan, every frame relayed to the rest.

There is no kernel vcan on the project's machines, and python-can's ``virtual``
bus stops at the process boundary. The hub gives each client a pty that looks
like a USB slcan adapter (``can.Bus(interface="slcan", channel=PATH)``); a frame
one client transmits is written to every other open port, like a broadcast bus.
It opens nothing but ptys: no socket, nothing outside the machine.

Run it::

    python -m onboard.links.slcan_hub --ports 3 [--link-dir /tmp/coophaul-can]

It prints one JSON line, ``{"ports": ["/dev/pts/7", ...], "links": [...], "pid": N}``,
then relays until SIGINT/SIGTERM, or, with ``--exit-with-parent``, until the
process that started it is gone, or, with ``--until-closed``, until its clients are
done: every port that was opened has been closed again (slcan's ``C``, which
python-can sends when a bus shuts down) and none has opened for ``CLOSED_GRACE_S``.
``--link-dir`` adds stable symlinks ``DIR/can0``, ``DIR/can1``... to the ports.

Semantics, as a bus: frames from one client reach the others in the order sent; a
port receives only between its ``O`` (open; ``L`` = listen-only) and ``C`` commands;
opening a port discards whatever an earlier client left unread; a client that stops
reading loses frames once ``max_backlog`` bytes are queued for it (counted), and
never slows the others. Malformed frame commands are answered with BEL, like an adapter.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import sys
import termios
import time
import tty
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

FRAME_COMMANDS = b"tTrRdDbB"
CLOSED_GRACE_S = 2.0  # a client's own set-up closes its port before it opens it (python-can's slcan: C, S6, O)
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_HEX = frozenset(b"0123456789abcdefABCDEF")
OK = b"\r"
BELL = b"\a"


def valid_frame_line(line: bytes) -> bool:
    """Whether ``line`` (no terminator) is a well-formed slcan frame command."""
    if not line or line[0] not in FRAME_COMMANDS:
        return False
    cmd = chr(line[0])
    id_len = 3 if cmd in "trdb" else 8
    head = 1 + id_len + 1
    if len(line) < head or not _HEX.issuperset(line[1:head]):
        return False
    if int(line[1 : 1 + id_len], 16) > (0x7FF if id_len == 3 else 0x1FFFFFFF):
        return False
    dlc = int(line[head - 1 : head], 16)
    if cmd in "tTrR":
        if dlc > 8:
            return False
        n_data = 0 if cmd in "rR" else dlc
    else:
        n_data = _FD_LENGTHS[dlc]
    body = line[head:]
    return len(body) == 2 * n_data and _HEX.issuperset(body)


@dataclass
class _Port:
    master: int
    slave: int  # kept open by the hub, so the master never sees a hang-up between clients
    path: str
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    is_open: bool = False
    listen_only: bool = False


class SlcanHub:
    """The relay itself; :meth:`serve` runs it in the calling thread."""

    def __init__(self, ports: int = 2, *, max_backlog: int = 1 << 16) -> None:
        if ports < 1:
            raise ValueError(f"ports must be >= 1, got {ports}")
        self.max_backlog = max_backlog
        self.relayed = 0  # frames accepted from a client
        self.dropped = 0  # (frame, port) deliveries lost to a full backlog
        self.opened = 0  # sessions clients opened (O or L)
        self._ports: list[_Port] = []
        for _ in range(ports):
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._ports.append(_Port(master, slave, os.ttyname(slave)))
        self._stopping = False  # set by stop(), also before serve() starts (a signal right after start-up)

    @property
    def paths(self) -> list[str]:
        return [p.path for p in self._ports]

    def serve(self, *, exit_with_parent: bool = False, until_closed: bool = False,
              grace_s: float = CLOSED_GRACE_S) -> str:
        """Relay until :meth:`stop` (e.g. from a signal handler) or, optionally, the parent exits or every client
        that opened a port has closed it again (none open for ``grace_s``); returns which: ``stopped``,
        ``parent_exited`` or ``closed``."""
        parent = os.getppid()
        idle_since: float | None = None  # when the last open port closed (None: one is open, or none ever was)
        poller = select.poll()
        by_fd = {p.master: p for p in self._ports}
        while not self._stopping:
            for p in self._ports:
                poller.register(p.master, select.POLLIN | (select.POLLOUT if p.outbuf else 0))
            try:
                events = poller.poll(200)
            except InterruptedError:
                continue
            for fd, ev in events:
                port = by_fd[fd]
                if ev & select.POLLIN:
                    self._read(port)
                if ev & select.POLLOUT and port.outbuf:
                    self._flush(port)
            if exit_with_parent and os.getppid() != parent:
                return "parent_exited"
            if until_closed and self.opened:
                if any(p.is_open for p in self._ports):
                    idle_since = None
                elif idle_since is None:
                    idle_since = time.monotonic()
                elif time.monotonic() - idle_since >= grace_s:
                    return "closed"
        return "stopped"

    def stop(self) -> None:
        self._stopping = True

    def close(self) -> None:
        for p in self._ports:
            for fd in (p.master, p.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._ports.clear()

    def _read(self, port: _Port) -> None:
        try:
            chunk = os.read(port.master, 1 << 16)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        port.inbuf += chunk
        while True:
            end = port.inbuf.find(b"\r")
            if end < 0:
                if len(port.inbuf) > 4096:  # no terminator in sight: garbage, not a command
                    port.inbuf.clear()
                return
            line = bytes(port.inbuf[:end]).strip(b"\n")
            del port.inbuf[: end + 1]
            if line:
                self._command(port, line)

    def _command(self, port: _Port, line: bytes) -> None:
        cmd = line[:1]
        if line[0] in FRAME_COMMANDS:
            if not port.is_open or port.listen_only or not valid_frame_line(line):
                self._queue(port, BELL)
                return
            self.relayed += 1
            out = line + OK
            for other in self._ports:
                if other is not port and other.is_open:
                    self._queue(other, out, frame=True)
        elif cmd in (b"O", b"L"):
            # A new session on this port: what a previous client left unread is not for it.
            termios.tcflush(port.slave, termios.TCIFLUSH)
            port.outbuf.clear()
            port.is_open, port.listen_only = True, cmd == b"L"
            self.opened += 1
            self._queue(port, OK)
        elif cmd == b"C":
            port.is_open = False
            self._queue(port, OK)
        elif cmd == b"V":
            self._queue(port, b"V1013" + OK)
        elif cmd == b"N":
            self._queue(port, b"NH%03d" % self._ports.index(port) + OK)
        elif cmd == b"F":
            self._queue(port, b"F00" + OK)
        elif cmd in (b"S", b"s", b"Y", b"Z", b"M", b"m", b"X", b"W", b"Q"):
            self._queue(port, OK)  # bitrate, filters, timestamps: meaningless on a software bus
        else:
            self._queue(port, BELL)

    def _queue(self, port: _Port, data: bytes, *, frame: bool = False) -> None:
        if len(port.outbuf) + len(data) > self.max_backlog:
            if frame:
                self.dropped += 1
            return
        port.outbuf += data
        self._flush(port)

    def _flush(self, port: _Port) -> None:
        try:
            n = os.write(port.master, port.outbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            port.outbuf.clear()
            return
        del port.outbuf[:n]


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m onboard.links.slcan_hub",
        description="A software CAN bus: N slcan pseudo-terminals relaying frames to each other. "
        "Prints one JSON line with the port paths, then runs until SIGINT/SIGTERM (or --until-closed: until its "
        "clients have closed their ports).",
    )
    ap.add_argument("--ports", type=int, default=2, help="number of slcan ports (clients) to create (1..64)")
    ap.add_argument("--link-dir", type=Path, help="also create symlinks DIR/can0, DIR/can1, ... to the ports "
                    "(a previous hub's links there are replaced, any other file refused)")
    ap.add_argument("--max-backlog", type=int, default=1 << 16, help="bytes queued per port before frames drop")
    ap.add_argument("--exit-with-parent", action="store_true", help="exit when the starting process exits")
    ap.add_argument("--until-closed", action="store_true",
                    help="exit once its clients are done: every port that was opened closed again (a client's bus "
                    f"shut down) and none open for {CLOSED_GRACE_S:g} s; a client killed without closing its port "
                    "keeps the hub up (SIGINT then)"),
    return ap.parse_args(argv)


MAX_PORTS = 64  # nodes on one software bus (each a pty pair): a fleet and its tools, with room to spare
MIN_BACKLOG = 64  # bytes: more than one slcan frame (at most 27 bytes with its terminator)


class HubError(Exception):
    """A bad option or a hub that cannot be set up; the message is one line."""


def _check(args: argparse.Namespace) -> None:
    """Every option, before a pty or a link is made."""
    if not 1 <= args.ports <= MAX_PORTS:
        raise HubError(f"--ports: must be in 1..{MAX_PORTS}, got {args.ports}")
    if args.max_backlog < MIN_BACKLOG:
        raise HubError(f"--max-backlog: must be at least {MIN_BACKLOG} bytes (one frame), got {args.max_backlog}")
    d = args.link_dir
    if d is None:
        return
    if os.path.lexists(d) and not d.is_dir():
        raise HubError(f"--link-dir: not a directory, got {str(d)!r}")
    for i in range(args.ports):  # a previous hub's links are replaced; anything else there is not ours
        link = d / f"can{i}"
        if os.path.lexists(link) and not link.is_symlink():
            raise HubError(f"--link-dir: {str(link)!r} exists and is not a link (not a hub's): remove it, or choose "
                           "another --link-dir")


def _make_links(d: Path, paths: list[str]) -> list[str]:
    try:
        d.mkdir(parents=True, exist_ok=True)
        made = []
        for i, path in enumerate(paths):
            link = d / f"can{i}"
            if link.is_symlink():
                link.unlink()
            link.symlink_to(path)
            made.append(str(link))
        return made
    except OSError as exc:
        raise HubError(f"--link-dir: cannot make the port links in {str(d)!r} ({exc.strerror or exc})") from None


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    links: list[str] = []
    hub: SlcanHub | None = None
    try:
        _check(args)
        try:
            hub = SlcanHub(args.ports, max_backlog=args.max_backlog)
        except OSError as exc:
            raise HubError(f"cannot open {args.ports} pseudo-terminals ({exc.strerror or exc})") from None
        if args.link_dir is not None:
            links = _make_links(args.link_dir, hub.paths)
        signal.signal(signal.SIGTERM, lambda *_: hub.stop())
        signal.signal(signal.SIGINT, lambda *_: hub.stop())
        print(json.dumps({"ports": hub.paths, "links": links, "pid": os.getpid()}), flush=True)
        why = hub.serve(exit_with_parent=args.exit_with_parent, until_closed=args.until_closed)
        if why == "closed":
            print(f"slcan_hub: every port closed again after {hub.opened} sessions, {hub.relayed} frames relayed; "
                  "exiting", file=sys.stderr, flush=True)
    except HubError as exc:
        print(f"slcan_hub: error: {exc}", file=sys.stderr)
        return 2
    finally:
        for link, path in zip(links, hub.paths if hub is not None else [], strict=False):
            with contextlib.suppress(OSError):
                if os.readlink(link) == path:  # still ours: not replaced by another hub meanwhile
                    os.unlink(link)
        if hub is not None:
            hub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
