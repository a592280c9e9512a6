"""A truck whose links refuse what they hear says why on stderr, instead of standing silently."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard.bundle import install_bundle
from onboard.contract.messages import TruckState
from onboard.contract.site import load_site
from onboard.links.base import Role
from onboard.links.can_link import CanLink
from onboard.runtime.link_health import LinkHealth

from .conftest import REPO


def _stats(bad_signature: int = 0, own_id: int = 0) -> dict[str, object]:
    return {"rejected": {"bad_signature": bad_signature, "bad_crc": 0}, "own_id": own_id}


def test_a_line_for_what_grew_since_the_last_one_at_most_every_period() -> None:
    health = LinkHealth(every_s=10.0)
    assert health.lines(0.0, {"peers": _stats()}) == []
    (line,) = health.lines(1.0, {"peers": _stats(bad_signature=30)})
    assert line.startswith("link peers: 30 frames refused as bad_signature") and "fleet key" in line
    assert health.lines(5.0, {"peers": _stats(bad_signature=80)}) == []  # within the period: quiet
    (line,) = health.lines(11.0, {"peers": _stats(bad_signature=100)})
    assert "70 frames refused as bad_signature" in line  # what grew since it last spoke
    assert health.lines(30.0, {"peers": _stats(bad_signature=100)}) == []  # nothing new
    (line,) = health.lines(31.0, {"bus": _stats(own_id=4)})
    assert "4 states claiming this truck's id" in line and "--truck" in line


def test_a_link_counts_states_that_claim_its_own_truck_id() -> None:
    channel = f"dup-{os.getpid()}"
    with CanLink.open("virtual", channel, truck=0, role=Role.RUNTIME) as mine, \
            CanLink.open("virtual", channel, truck=0, role=Role.RUNTIME) as twin:
        for _ in range(3):
            twin.send(TruckState(0, 1.0, 0.5, 0.0, 0.0, 0, False, False, 0, 0))
            mine.send(TruckState(0, 1.0, 0.5, 0.0, 0.0, 0, False, False, 0, 0))
            time.sleep(0.02)
        time.sleep(0.1)
        assert mine.recv(0.1) is None and twin.recv(0.1) is None  # not delivered as a peer
        assert mine.stats.own_id == 3 and twin.stats.own_id == 3


@pytest.fixture()
def root(greedy_bundle: tuple[Path, Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    bundle, _, pub = greedy_bundle
    r = tmp_path / "root"
    install_bundle(bundle, r, 0, pub, load_site("default").sha256)
    return r, pub


def test_a_runtime_hearing_its_peer_signed_with_another_fleet_key_says_so(root: tuple[Path, Path],
                                                                          tmp_path: Path) -> None:
    from onboard.links.mavlink_keys import generate_key, save_key
    from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts, free_port_offset

    r, pub = root
    ours = save_key(tmp_path / "ours.key", generate_key())
    other = generate_key()
    offset = free_port_offset(2)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "onboard.runtime", "--root", str(r), "--truck", "0", "--pub",
                             str(pub), "--link", "mavlink", "--key", str(ours), "--port-offset", str(offset),
                             "--max-seconds", "30"], stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    lines: list[str] = []
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 20.0
        with MavlinkLink.peer(1, [0], other, ports=MavlinkPorts().shifted(offset)) as peer:
            # the peer's states, until the runtime has said why it refuses them (however long its start takes)
            while not any("bad_signature" in ln for ln in lines) and time.monotonic() < deadline:
                peer.send(TruckState(1, 3.0, 0.5, 0.0, 0.0, 0, False, False, 0, 0))
                if select.select([proc.stderr], [], [], 0.05)[0]:
                    lines.append(proc.stderr.readline())
        proc.terminate()
        _, rest = proc.communicate(timeout=30)
        lines += rest.splitlines()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, lines  # none of its peer's frames ever verified (onboard.links.signature_watch)
    (line,) = [ln for ln in lines if "bad_signature" in ln]
    assert line.startswith("onboard truck 0: link peers: ") and "a fleet key other than this truck's" in line
