"""The feature itself: two trucks, each a real runtime process, finish the test task over each wire.

Real subprocesses throughout (the slcan hub, ``python -m firmware_sim``, one ``python -m
onboard.runtime`` per truck); the bundle is the greedy imitation exported with the real export
tool, so the task must finish, and the ground truth must show no separation violation. Then the
safety layer in the loop: an e-stop from the ground station stops every truck, and a truck whose
process dies makes its peer veto ``peer_stale`` and stand.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from firmware_sim.sil import Sil, SilConfig, run_sil

from .test_realtime import _may_use_fifo

SPEEDUP = 6.0  # 0.33 s per decision step: a test task in about half a minute
LINKS = ["can", "mavlink"]


def _say(msg: str) -> None:
    print(f"sil: {msg}", file=sys.stderr, flush=True)


@pytest.mark.parametrize("link", LINKS)
def test_two_trucks_finish_the_test_task_with_no_collision(greedy_bundle: tuple[Path, Path, Path], link: str,
                                                           tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bundle, _, pub = greedy_bundle
    # paths as a user types them, relative to a directory of their own (the processes start elsewhere)
    monkeypatch.chdir(tmp_path)
    result = run_sil(SilConfig(Path(os.path.relpath(bundle)), link=link, pub=Path(os.path.relpath(pub)),
                               timeout_s=150.0, speedup=SPEEDUP, workdir=Path("sil")), _say)
    _say(f"{link}: finished {result['finished']} in {result['decision_steps']} decision steps, {result['wall_s']} s, "
         f"vetoes {result['vetoes']}, closest {result['min_distance_m']} m ({result.get('closest')})")
    for key in ("site", "link", "trucks", "finished", "decision_steps", "wall_s", "loads_delivered", "vetoes",
                "collisions", "link_stats"):
        assert key in result
    assert result["finished"] and result["loads_delivered"] == 8
    assert result["loads_reported"] == 8  # the runtimes' own count agrees with the ground truth
    assert result["collisions"] == 0 and result["min_distance_m"] >= 0.6
    # the greedy dispatcher takes 69 steps in the environment; the physical trucks wait a little more
    assert 69 <= result["decision_steps"] <= 130
    assert not {"estop", "peer_stale", "firmware_timeout", "off_map"} & set(result["vetoes"])
    for rt in result["runtimes"]:
        assert rt["forbidden_modules"] == []
        assert rt["rss_mb"] > 0  # reported; the 150 MB memory target is shown by `coophaul bench onboard`
        parts = rt["rss_parts_mb"]  # its own memory, and shared libraries' pages
        assert parts["anon"] > 10 and parts["file"] > 10 and abs(parts["anon"] + parts["file"] - rt["rss_mb"]) < 5
        assert rt["send_errors"] == 0
        assert rt["backlog"]["read_ahead"] > 0  # messages read and fused in the window before a tick, not in it
        # every tick timed from reading the links to the command sent, the decisions after it
        assert rt["tick_us"]["n"] > rt["decision_us"]["n"] > 0, rt
        assert {k: v["n"] for k, v in rt["tick_parts_us"].items()} == dict.fromkeys(("read", "control", "send"),
                                                                                  rt["tick_us"]["n"]), rt
        assert 0 < rt["broadcast_us"]["n"] < rt["tick_us"]["n"], rt  # a state every few ticks, after the command
        assert rt["loop_policy"].startswith("fifo") == _may_use_fifo(), rt  # real-time by default where it may
    stats = result["link_stats"]
    assert all(v["delivered"] > 100 for s in stats["runtimes"].values() for v in s.values())
    assert stats["firmware"] and all(v["delivered"] > 100 for v in stats["firmware"].values())


def _world(sil: Sil) -> list[dict[str, Any]]:
    return sil.world_status.get("trucks") or []


def _vetoes(sil: Sil, truck: int) -> list[str]:
    return (sil.summary(truck) or {}).get("active_vetoes", [])


def _state(sil: Sil) -> str:
    """What a failed step of the e-stop test saw: the world's trucks, each runtime's vetoes, and where the logs are."""
    return f"world {_world(sil)}; vetoes {[_vetoes(sil, i) for i in range(sil.n)]}; logs in {sil.dir}"


@pytest.mark.parametrize("link", LINKS)
def test_estop_stops_every_truck_and_a_dead_peer_stops_the_other(greedy_bundle: tuple[Path, Path, Path], link: str,
                                                                  tmp_path: Path) -> None:
    bundle, _, pub = greedy_bundle
    config = SilConfig(bundle, link=link, pub=pub, timeout_s=120.0, speedup=SPEEDUP, workdir=tmp_path / "sil",
                       monitor=True)
    with Sil(config, _say) as sil:
        assert sil.wait_until(lambda: sil.operating() and all(t["odometer_m"] > 1.0 for t in _world(sil)), 60.0,
                              "trucks under way")

        sil.estop(True)
        stopped = sil.wait_until(lambda: all(t["speed_mps"] == 0.0 and t["estop"] for t in _world(sil))
                                 and all("estop" in _vetoes(sil, i) for i in range(sil.n)), 5.0, "e-stop")
        assert stopped, (_world(sil), [_vetoes(sil, i) for i in range(sil.n)])
        odo = [t["odometer_m"] for t in _world(sil)]
        time.sleep(1.0)
        assert [t["odometer_m"] for t in _world(sil)] == pytest.approx(odo, abs=0.01), _state(sil)  # they stay put

        sil.estop(False)
        assert sil.wait_until(lambda: any(t["odometer_m"] > o + 0.5 for t, o in zip(_world(sil), odo, strict=True)),
                              10.0, "released"), _state(sil)

        sil.kill_truck(1)
        assert sil.wait_until(lambda: "peer_stale" in _vetoes(sil, 0) and _world(sil)[0]["speed_mps"] == 0.0
                              and _world(sil)[1]["speed_mps"] == 0.0, 5.0, "truck 1 killed"), _state(sil)
        assert _world(sil)[1]["watchdog_trips"] >= 1, _state(sil)  # its firmware braked on its own
        moved = _world(sil)[0]["odometer_m"]
        time.sleep(1.0)
        assert _world(sil)[0]["odometer_m"] == pytest.approx(moved, abs=0.01), _state(sil)
        assert "peer_stale" in (sil.summary(0) or {}).get("vetoes", {}), _state(sil)


@pytest.mark.parametrize("link", LINKS)
def test_trucks_whose_computers_stall_still_finish(greedy_bundle: tuple[Path, Path, Path], link: str,
                                                   tmp_path: Path) -> None:
    """Every 0.5-1.5 s one runtime, at random, is stopped for 100 ms (its firmware drives on the last command);
    what it reads afterwards is a backlog, which it must feed at the times it was sent (onboard.contract.arrival).

    At this level the task also finished with read-time stamps (4 of 4 runs), so what this test shows is that
    the loop survives stalls and that the backlog path is taken; what the send times are worth shows at
    150 ms every 0.6 s (finished 9 of 10 runs against 1 of 5 with read-time stamps), which fails too often
    to be a CI test (BENCHMARKS.md, "Stalls"); tests/onboard/test_arrival.py tests the stamping itself. The
    stalled truck is blind for 100 ms (0.3 m at full speed), beyond the layer's 60 ms reaction budget: 0.5 m
    is asserted, not the 0.6 m minimum separation (0.66-0.73 m in those eight runs)."""
    bundle, _, pub = greedy_bundle
    result = run_sil(SilConfig(bundle, link=link, pub=pub, timeout_s=120.0, speedup=SPEEDUP, workdir=tmp_path / "sil",
                               stall_ms=100.0, stall_every_s=1.0), _say)
    _say(f"{link} with stalls {result['stalls']}: finished {result['finished']} in {result['decision_steps']} decision "
         f"steps, vetoes {result['vetoes']}, closest {result['min_distance_m']} m ({result.get('closest')}), "
         f"backlogs {[rt['backlog'] for rt in result['runtimes']]}")
    assert result["stalls"]["count"] >= 15
    assert all(rt["stalls"] >= 4 for rt in result["runtimes"])
    # each stall's backlog read to its end (Link.recv_backlog), so spread back over most of the 100 ms
    assert all(rt["backlog"]["catch_ups"] >= 4 and rt["backlog"]["max_backdate_ms"] >= 60.0
               for rt in result["runtimes"])
    assert result["finished"] and result["loads_delivered"] == 8
    assert result["decision_steps"] <= 110  # 78-102 in eight runs; unstalled 77-89
    assert result["min_distance_m"] >= 0.5
