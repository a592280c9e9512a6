"""The slcan hub as a bus: broadcast to other open ports only, listen-only, BEL for bad commands, a new
session does not see old frames, a reader that stops loses frames without slowing the others; the CLI.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.links.slcan_hub import SlcanHub, valid_frame_line

from .harness import REPO


@pytest.fixture
def hub() -> Iterator[SlcanHub]:
    h = SlcanHub(3, max_backlog=2048)
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(2)
    h.close()


class Client:
    """A raw slcan client on one hub port (what python-can's slcan bus does underneath)."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.buf = b""

    def cmd(self, line: bytes) -> None:
        os.write(self.fd, line + b"\r")

    def lines(self, n: int, timeout: float = 2.0) -> list[bytes]:
        deadline = time.monotonic() + timeout
        while self.buf.count(b"\r") + self.buf.count(b"\a") < n and time.monotonic() < deadline:
            if select.select([self.fd], [], [], 0.05)[0]:
                self.buf += os.read(self.fd, 4096)
        out = []
        while len(out) < n and self.buf:
            i = min(j for j in (self.buf.find(b"\r"), self.buf.find(b"\a")) if j >= 0)
            out.append(self.buf[: i + 1])
            self.buf = self.buf[i + 1 :]
        return out

    def silent(self, wait: float = 0.15) -> bool:
        return not select.select([self.fd], [], [], wait)[0] and not self.buf

    def close(self) -> None:
        os.close(self.fd)


def test_frame_syntax() -> None:
    assert valid_frame_line(b"t1232AABB") and valid_frame_line(b"T1FFFFFFF0") and valid_frame_line(b"r1230")
    assert valid_frame_line(b"d1239" + b"00" * 12)
    for bad in (b"t12", b"t1232AAB", b"t8000", b"t1239" + b"00" * 9, b"tXYZ0", b"T200000000", b"x"):
        assert not valid_frame_line(bad), bad


def test_broadcast_to_other_open_ports_only(hub: SlcanHub) -> None:
    a, b, c = (Client(p) for p in hub.paths)
    try:
        for cl in (a, b):
            cl.cmd(b"O")
            assert cl.lines(1) == [b"\r"]
        a.cmd(b"t1232BEEF")
        assert b.lines(1) == [b"t1232BEEF\r"]
        assert a.silent() and c.silent()  # no echo; c never opened
        c.cmd(b"L")
        assert c.lines(1) == [b"\r"]
        c.cmd(b"t0010")  # listen-only may not transmit
        assert c.lines(1) == [b"\a"]
        b.cmd(b"t0010")
        assert a.lines(1) == [b"t0010\r"] and c.lines(1) == [b"t0010\r"]
        a.cmd(b"t12")  # malformed
        assert a.lines(1) == [b"\a"] and b.silent()
        a.cmd(b"V")
        assert a.lines(1)[0].startswith(b"V")
        a.cmd(b"C")
        assert a.lines(1) == [b"\r"]
        b.cmd(b"t0010")
        assert a.silent()
        assert hub.relayed == 3
    finally:
        for cl in (a, b, c):
            cl.close()


def test_a_new_session_does_not_see_old_frames(hub: SlcanHub) -> None:
    a, b = Client(hub.paths[0]), Client(hub.paths[1])
    a.cmd(b"O")
    b.cmd(b"O")
    assert a.lines(1) == [b"\r"] and b.lines(1) == [b"\r"]
    for i in range(5):
        a.cmd(b"t00%d0" % i)
    time.sleep(0.2)
    b.close()  # gone without reading or closing the channel
    b = Client(hub.paths[1])
    try:
        b.cmd(b"O")
        assert b.lines(1) == [b"\r"]
        a.cmd(b"t7770")
        assert b.lines(1) == [b"t7770\r"]
    finally:
        a.close()
        b.close()


def test_a_stalled_reader_drops_frames_but_does_not_slow_others(hub: SlcanHub) -> None:
    a, b, c = (Client(p) for p in hub.paths)
    try:
        for cl in (a, b, c):
            cl.cmd(b"O")
            assert cl.lines(1) == [b"\r"]
        n = 3000
        received = 0
        for i in range(n):
            a.cmd(b"t%03X1%02X" % (i % 0x7FF, i % 256))
            if i % 100 == 99:
                received += len(c.lines(100, timeout=2.0))  # c keeps up; b never reads
        assert received == n
        assert hub.dropped > 0
    finally:
        for cl in (a, b, c):
            cl.close()


def test_cli_prints_ports_makes_links_and_stops_on_sigterm(tmp_path: Path) -> None:
    link_dir = tmp_path / "can"
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.links.slcan_hub", "--ports", "2", "--link-dir", str(link_dir)],
        stdout=subprocess.PIPE,
        cwd=REPO,
        text=True,
    )
    try:
        assert proc.stdout is not None
        info = json.loads(proc.stdout.readline())
        assert len(info["ports"]) == 2 and info["links"] == [str(link_dir / "can0"), str(link_dir / "can1")]
        assert os.path.realpath(link_dir / "can1") == info["ports"][1]
        from onboard.contract.messages import EStop
        from onboard.links.can_link import CanLink

        with (
            CanLink.open("slcan", info["links"][0], truck=0) as x,
            CanLink.open("slcan", info["links"][1], truck=1) as y,
        ):
            x.send(EStop(0, True))
            assert y.recv(2.0) == EStop(0, True)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
        assert not (link_dir / "can0").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_rejects_zero_ports() -> None:
    r = subprocess.run([sys.executable, "-m", "onboard.links.slcan_hub", "--ports", "0"], cwd=REPO, capture_output=True)
    assert r.returncode == 2 and b"--ports" in r.stderr


@pytest.mark.parametrize(("args", "needle"), [
    (["--ports", "100000"], "--ports: must be in 1..64, got 100000"),
    (["--max-backlog", "0"], "--max-backlog: must be at least 64 bytes"),
    (["--link-dir", "FILE"], "--link-dir: not a directory"),
    (["--link-dir", "DIR"], "exists and is not a link (not a hub's)"),
])
def test_cli_refuses_bad_options_in_one_line_and_leaves_a_users_files(tmp_path: Path, args: list[str],
                                                                     needle: str) -> None:
    """A file of the user's named can0 in --link-dir is never replaced (nor, at exit, removed)."""
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "DIR").mkdir()
    (tmp_path / "DIR" / "can0").write_text("my notes\n")
    args = [a.replace("FILE", str(tmp_path / "FILE")).replace("DIR", str(tmp_path / "DIR")) for a in args]
    r = subprocess.run([sys.executable, "-m", "onboard.links.slcan_hub", *args], cwd=REPO, capture_output=True,
                       text=True, timeout=30)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("slcan_hub: error: ") and needle in lines[0]
    assert (tmp_path / "DIR" / "can0").read_text() == "my notes\n" and (tmp_path / "FILE").read_text() == "x"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["DIR", "FILE", "can0"]


def test_cli_replaces_a_previous_hubs_links(tmp_path: Path) -> None:
    """Links left by a hub that was killed are replaced, and removed at exit."""
    (tmp_path / "can0").symlink_to("/dev/pts/nonexistent")
    proc = subprocess.Popen([sys.executable, "-m", "onboard.links.slcan_hub", "--ports", "1", "--link-dir",
                             str(tmp_path)], stdout=subprocess.PIPE, cwd=REPO, text=True)
    try:
        assert proc.stdout is not None
        info = json.loads(proc.stdout.readline())
        assert os.readlink(tmp_path / "can0") == info["ports"][0]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
        assert not os.path.lexists(tmp_path / "can0")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_until_closed_exits_once_its_last_client_closes_its_port(tmp_path: Path) -> None:
    """A by-hand session's hub goes by itself: up while any client has its port open, gone once the last closed."""
    from onboard.contract.messages import EStop
    from onboard.links.can_link import CanLink

    proc = subprocess.Popen([sys.executable, "-m", "onboard.links.slcan_hub", "--ports", "3", "--until-closed",
                             "--link-dir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO,
                            text=True)
    try:
        assert proc.stdout is not None
        info = json.loads(proc.stdout.readline())
        time.sleep(3.0)  # no client yet: it waits for one, however long
        assert proc.poll() is None
        with CanLink.open("slcan", info["links"][0], truck=0) as x:
            with CanLink.open("slcan", info["links"][1], truck=1) as y:
                x.send(EStop(0, True))
                assert y.recv(2.0) == EStop(0, True)
            time.sleep(3.0)  # one client gone, one still open: the bus stays
            assert proc.poll() is None
            x.send(EStop(0, False))
        assert proc.wait(10) == 0
        assert "every port closed again after 2 sessions, 2 frames relayed" in proc.stderr.read()
        assert not os.path.lexists(tmp_path / "can0")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
