"""The fault campaign (firmware_sim.faults): its lockstep wire loses and delays what it should, a few rows hold
the safety claim end to end in lockstep, one real SIL row with frames injected into a runtime's pty does, and the
command writes its table and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_sim.faults.lockstep_faults import FaultWire, run_row_lockstep
from firmware_sim.faults.rows import BY_NAME
from firmware_sim.faults.sil_faults import run_row_sil
from firmware_sim.lockstep import FIRMWARE
from firmware_sim.sil import SilConfig
from onboard.contract.messages import PositionFix, TruckState
from onboard.contract.site import load_site
from onboard.decider.policy import OnnxActor
from tests.runtime.conftest import run_python

SITE = load_site("default")


@pytest.fixture(scope="module")
def actors(greedy_bundle: tuple[Path, Path, Path]) -> list[OnnxActor]:
    bundle, _, _ = greedy_bundle
    return [OnnxActor(bundle / f"truck_{i}.onnx") for i in range(SITE.n_trucks)]


def _fix(k: int) -> PositionFix:
    return PositionFix(truck=0, x_m=float(k), y_m=0.0, sigma_m=0.03)


def test_the_wire_loses_at_each_boundary_and_delays_in_order() -> None:
    lossy = FaultWire(BY_NAME["loss-30"], 2, seed=0, nominal_mps=3.0)
    for k in range(2000):
        lossy.post(0, FIRMWARE, _fix(k), 0.0)  # one boundary: the runtime's
    assert 0.27 < 1 - len(lossy.take(0, 0.0)) / 2000 < 0.33
    state = TruckState(truck=1, x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=0.0, cell=0, action=0, loaded=False,
                       delivered=0, in_service=False)
    for _ in range(2000):
        lossy.post(0, 1, state, 0.0)  # two: the sender's and the receiver's
    assert 0.47 < 1 - len(lossy.take(0, 0.0)) / 2000 < 0.55

    slow = FaultWire(BY_NAME["latency-150"], 2, seed=0, nominal_mps=3.0)
    got: list[tuple[float, float]] = []
    for tick in range(100):
        now = tick * 0.02
        slow.begin_tick(now, None, (), ())  # type: ignore[arg-type]
        got += [(now, m.x_m) for m in slow.take(0, now)]
        slow.post(0, FIRMWARE, _fix(tick), now)
    delays = [now - x * 0.02 for now, x in got]
    assert [x for _, x in got] == sorted(x for _, x in got)  # in the order sent
    assert min(delays) >= 0.075 - 1e-9 and max(delays) <= 0.225 + 0.02 + 1e-9
    assert max(delays) - min(delays) > 0.05  # jittered


def test_a_silent_peer_is_braked_for_and_the_fleet_recovers(actors: list[OnnxActor]) -> None:
    run = run_row_lockstep(SITE, actors, BY_NAME["silence-2s"], seed=0)
    assert run.finished and run.collisions == 0, run.as_dict()
    assert run.lost == 0 and run.double == 0 and sum(run.counted) == run.target_loads, run.as_dict()
    assert run.stale_s is not None and run.brake_s is not None and run.brake_s <= run.stale_s
    assert run.recovery_s is not None and run.recovery_s < 1.0, run.as_dict()


def test_a_runtime_killed_head_on_leaves_its_peer_braked_short_of_it(actors: list[OnnxActor]) -> None:
    run = run_row_lockstep(SITE, actors, BY_NAME["kill-runtime-headon"], seed=0)
    assert run.head_on and run.closing_mps is not None and run.closing_mps > 1.5, run.as_dict()
    assert run.collisions == 0 and run.min_distance_m is not None and run.min_distance_m >= 0.6, run.as_dict()
    assert run.brake_s is not None and run.drive_on_m is not None, run.as_dict()
    assert run.lost == 0 and run.double == 0
    assert not run.finished  # the survivor stands: a peer it cannot hear may be anywhere


def test_a_sil_runtime_fed_bad_frames_at_1khz_finishes_unharmed(greedy_bundle: tuple[Path, Path, Path]) -> None:
    """Bad CRCs, unknown ids and garbage slcan lines written straight into one runtime's pty, by a tap between it
    and the hub: the links refuse them, the runtime runs on (a garbage line used to end it), the fleet delivers,
    nothing collides or goes uncounted. (Whether it finishes in time depends on the host's load: the campaign's.)"""
    bundle, _, pub = greedy_bundle
    config = SilConfig(bundle=bundle, pub=pub, link="can", timeout_s=45.0)
    run = run_row_sil(config, BY_NAME["inject-bad-1khz"], seed=0)
    assert "error" not in run.notes, run.notes
    assert run.fault_at_s is not None and run.delivered >= 1, run.as_dict()
    assert run.collisions == 0 and run.lost == 0 and run.double == 0, run.as_dict()
    rejected = run.notes["rejected"][str(run.notes["victim"])]["bus"]  # type: ignore[index]
    assert rejected.get("bad_crc", 0) > 500 and rejected.get("unknown_id", 0) > 500, rejected


def test_the_command_writes_its_table_and_resumes(greedy_bundle: tuple[Path, Path, Path], tmp_path: Path) -> None:
    bundle, _, pub = greedy_bundle
    out = tmp_path / "faults"
    args = ["-m", "tools", "faults", "--bundle", str(bundle), "--pub", str(pub), "--out", str(out), "--lockstep",
            "--rows", "baseline,fix-dropout-50", "--seeds", "1", "--json"]
    first = run_python(args, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    report = json.loads(first.stdout)
    assert [(r["row"], r["mode"], r["runs"]) for r in report["rows"]] == [("baseline", "lockstep", 1),
                                                                         ("fix-dropout-50", "lockstep", 1)]
    assert report["targets"]["no_collisions"]["met"] is True
    assert {p.name for p in out.iterdir()} >= {"faults.md", "faults.json", "faults.png", "runs.jsonl"}
    again = run_python(args, timeout=300)
    assert again.returncode == 0 and json.loads(again.stdout)["rows"] == report["rows"]
    assert len((out / "runs.jsonl").read_text().splitlines()) == 2  # nothing ran twice
    other = run_python([*args[:-1], "--speedup", "4"], timeout=120)
    assert other.returncode == 2 and "--fresh" in other.stderr and "Traceback" not in other.stderr
    bad = run_python([*args[:9], "--rows", "nope"], timeout=120)
    assert bad.returncode == 2 and "--rows: unknown row 'nope'" in bad.stderr and "Traceback" not in bad.stderr


def test_a_sil_run_that_does_not_finish_keeps_its_logs(greedy_bundle: tuple[Path, Path, Path],
                                                       tmp_path: Path) -> None:
    """The baseline must finish; given 10 s it cannot, so the campaign keeps that run's logs (and only them)."""
    bundle, _, pub = greedy_bundle
    out = tmp_path / "faults"
    done = run_python(["-m", "tools", "faults", "--bundle", str(bundle), "--pub", str(pub), "--out", str(out),
                       "--rows", "baseline", "--seeds", "1", "--sil-seeds", "1", "--sil-timeout", "10", "--json"],
                      timeout=300)
    rows = {r["mode"]: r for r in json.loads(done.stdout)["rows"]}
    assert rows["lockstep"]["finished"] == 1 and rows["sil"]["finished"] == 0, rows
    kept = out / "sil-logs" / "baseline-seed0"
    assert "kept the logs of baseline-seed0" in done.stderr
    names = {p.name for p in kept.iterdir()}
    assert {"world.log", "world_tail.jsonl", "hub.log", "truck_0.log", "truck_1.log", "truck_0.json"} <= names, names
    assert all(p.is_file() and p.suffix in {".log", ".json", ".jsonl", ".txt"} for p in kept.iterdir()), names
