"""A truck given another fleet key than its peer says so in one line while it runs, and its bounded run fails.

Two real runtime processes over MAVLink (UDP on 127.0.0.1) hear each other's signed states: with two keys every
frame fails the signature check, with one key none does. The watch's timing is checked with a clock of its own.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.bundle import install_bundle
from onboard.contract.site import load_site
from onboard.links.mavlink_keys import generate_key, save_key
from onboard.links.mavlink_link import free_port_offset
from onboard.links.signature_watch import SignatureTally, SignatureWatch

from .conftest import REPO

LINE = re.compile(r"^onboard truck (\d): all (\d+) frames from truck (\d) failed the signature check: wrong --key\?$")


def _pair(greedy_bundle: tuple[Path, Path, Path], tmp: Path, same_key: bool) -> list[tuple[int, list[str]]]:
    """Trucks 0 and 1, each in its own process for a bounded run: (exit code, stderr lines) of each."""
    bundle, _, pub = greedy_bundle
    site = load_site("default")
    offset = free_port_offset(2)
    key = save_key(tmp / "fleet.key", generate_key())
    procs = []
    for truck in (0, 1):
        root = tmp / f"root{truck}"
        install_bundle(bundle, root, truck, pub, site.sha256)
        own = key if same_key or truck == 0 else save_key(tmp / "other.key", generate_key())
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "onboard.runtime", "--root", str(root), "--truck", str(truck), "--pub", str(pub),
             "--link", "mavlink", "--key", str(own), "--port-offset", str(offset), "--max-seconds", "8"],
            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO))
    out = []
    for proc in procs:
        try:
            _, err = proc.communicate(timeout=90)
        finally:
            if proc.poll() is None:
                proc.kill()
        out.append((proc.returncode, err.splitlines()))
    return out


def test_two_trucks_with_different_keys_each_say_the_other_fails_every_signature_and_exit_non_zero(
        greedy_bundle: tuple[Path, Path, Path], tmp_path: Path) -> None:
    for truck, (code, lines) in enumerate(_pair(greedy_bundle, tmp_path, same_key=False)):
        said = [m for m in map(LINE.match, lines) if m]
        other = 1 - truck
        # once while it runs, once more as the verdict at the end, both about the peer that never verified
        assert len(said) == 2, lines
        assert all(int(m[1]) == truck and int(m[3]) == other and int(m[2]) > 0 for m in said), lines
        assert int(said[1][2]) >= int(said[0][2])  # the verdict counts every frame of the run
        assert code == 1, lines


def test_two_trucks_with_one_key_say_nothing_of_signatures_and_exit_zero(
        greedy_bundle: tuple[Path, Path, Path], tmp_path: Path) -> None:
    for code, lines in _pair(greedy_bundle, tmp_path, same_key=True):
        assert code == 0 and not any("signature" in ln for ln in lines), lines


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Link:
    def __init__(self, clock: _Clock) -> None:
        self.signatures = SignatureTally(clock)


def _packet(sysid: int, compid: int) -> bytes:
    return bytes([0xFD, 0, 1, 0, 0, sysid, compid, 0, 0, 0, 0, 0])


@pytest.mark.parametrize(("compid", "who"), [(191, "truck 2"), (1, "truck 2's firmware")])
def test_a_sender_is_named_once_after_a_second_of_nothing_but_failures(compid: int, who: str) -> None:
    clock = _Clock()
    link = _Link(clock)
    watch = SignatureWatch([link], after_s=1.0, clock=clock)
    good = _packet(1, 191)
    for k in range(10):  # 10 Hz for a second: one sender failing, one passing, a MAVLink 1 packet uncounted
        clock.t = 0.1 * k
        link.signatures.count(_packet(3, compid), passed=False, bad_signature=True)
        link.signatures.count(good, passed=True, bad_signature=False)
        link.signatures.count(b"\xfe" + bytes(11), passed=False, bad_signature=True)
        assert watch.lines() == []  # under a second since its first failure
    clock.t = 1.0
    assert watch.lines() == [f"all 10 frames from {who} failed the signature check: wrong --key?"]
    assert watch.lines() == []  # said once
    assert watch.verdict() == f"all 10 frames from {who} failed the signature check: wrong --key?"
    link.signatures.count(_packet(3, compid), passed=True, bad_signature=False)  # one frame of it verified after all
    assert watch.verdict() is None and watch.finish() == 0
