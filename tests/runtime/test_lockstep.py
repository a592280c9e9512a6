"""The fleet in lockstep: real runtimes, real firmware logic, real ONNX actors, one simulated clock.

Deterministic (the same seed gives the same run), so it pins what the SIL can only sample: the
greedy imitation must bring the swarm home from every seed without a separation violation, and a
run replays exactly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_sim.firmware import FirmwareConfig
from firmware_sim.lockstep import run_lockstep
from onboard.policy import OnnxActor
from onboard.site import load_site

SITE = load_site("default")


@pytest.fixture(scope="module")
def actors(greedy_bundle: tuple[Path, Path, Path]) -> list[OnnxActor]:
    bundle, _, _ = greedy_bundle
    return [OnnxActor(bundle / f"truck_{i}.onnx") for i in range(SITE.n_trucks)]


def test_a_run_replays_exactly(actors: list[OnnxActor]) -> None:
    a, b = (run_lockstep(SITE, actors, seed=3, timeout_s=20.0) for _ in range(2))
    assert a == b
    assert a.delivered > 0  # it got somewhere in 20 simulated seconds
    other = run_lockstep(SITE, actors, seed=4, timeout_s=20.0)
    assert other.min_distance_m != a.min_distance_m  # the seed is the sensors' noise: another run


def test_rehearsed_decisions_change_nothing_the_fleet_does(actors: list[OnnxActor]) -> None:
    """The runtime's loop rehearses a decision before each tick (onboard.rehearsal) with the live actor: the
    same ONNX session and its bound buffers. A whole run with rehearsals is the run without them, bit for bit
    (the closest approach to the last digit), but for the rehearsals counted."""
    plain = run_lockstep(SITE, actors, seed=3, timeout_s=30.0)
    rehearsed = run_lockstep(SITE, actors, seed=3, timeout_s=30.0, rehearse=True)
    assert plain.rehearsals == 0 and rehearsed.rehearsals > 1_000, rehearsed.as_dict()
    assert replace(rehearsed, rehearsals=0) == plain
    assert plain.delivered > 0 and plain.decision_steps > 10  # it decided, and got somewhere


def test_foreseeing_decisions_changes_nothing_the_fleet_does(actors: list[OnnxActor]) -> None:
    """After each tick the runtime's loop asks whether the next may decide (``TruckRuntime.decision_ahead``), to
    wake earlier for it: a question only. A run that asks is the run that does not, but for what it counts."""
    asked = run_lockstep(SITE, actors, seed=3, timeout_s=30.0)
    plain = run_lockstep(SITE, actors, seed=3, timeout_s=30.0, foresee=False)
    assert plain.foreseen_ticks == 0 and asked.decisions_foreseen > 10, asked.as_dict()
    assert replace(asked, decisions_foreseen=0, foreseen_ticks=0) == plain


@pytest.mark.parametrize("seed", range(6))
def test_the_greedy_swarm_finishes_from_every_seed_without_a_violation(actors: list[OnnxActor], seed: int) -> None:
    r = run_lockstep(SITE, actors, seed=seed)
    assert r.finished and r.delivered == SITE.task.target_loads, r.as_dict()
    assert r.collisions == 0 and r.min_distance_m >= 0.6, r.as_dict()
    assert r.decision_steps <= 100, r.as_dict()  # the environment's greedy dispatcher needs 69; measured 78-84
    # nearly every decision foreseen one tick ahead (measured: all of them), at under 2 ticks per decision
    assert r.decisions_foreseen >= 0.9 * r.decisions and r.foreseen_ticks <= 3 * r.decisions, r.as_dict()


def test_lost_fixes_and_outliers_slow_it_down_but_it_still_finishes(actors: list[OnnxActor]) -> None:
    """A fifth of the fixes lost and one in twenty a jump of 1-2 units: the filter gates the jumps and
    coasts over the gaps."""
    r = run_lockstep(SITE, actors, seed=1, firmware=FirmwareConfig(fix_dropout=0.2, outlier_probability=0.05))
    assert r.finished and r.collisions == 0, r.as_dict()


def test_stalls_replay_exactly_and_the_greedy_swarm_still_finishes_under_them(actors: list[OnnxActor]) -> None:
    """150 ms stalls every 0.6 s (a quarter of the time stopped, as `coophaul sim --stall-ms 150` does to the
    processes): the stalled runtime reads, ticks and sends nothing while its firmware drives on, then reads
    the backlog as the real runtime does."""
    calm = run_lockstep(SITE, actors, seed=2)
    a, b = (run_lockstep(SITE, actors, seed=2, stall_ms=150.0, stall_every_s=0.6, timeout_s=180.0) for _ in range(2))
    assert a == b
    assert a.finished and a.collisions == 0, a.as_dict()
    # one stall per 0.6 s (0.3-0.9 s) plus its own 0.15 s, from the start of operation
    assert 0.7 * a.sim_s / 0.75 < a.stalls < 1.3 * a.sim_s / 0.75, a.as_dict()
    assert calm.stalls == 0 and (a.sim_s, a.min_distance_m) != (calm.sim_s, calm.min_distance_m)  # they did something


def test_the_cli_runs_seeds_in_lockstep_and_refuses_an_unverified_bundle(greedy_bundle: tuple[Path, Path, Path],
                                                                          tmp_path: Path) -> None:
    bundle, _, pub = greedy_bundle
    cmd = [sys.executable, "-m", "tools", "sim", "--bundle", str(bundle), "--lockstep", "2", "--seed", "5"]
    proc = subprocess.run([*cmd, "--pub", str(pub), "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["seeds"] == 2 and out["finished"] == 2 and [r["seed"] for r in out["runs"]] == [5, 6]
    assert "seed 5: finished 8/8 loads" in proc.stderr
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)  # no --pub
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "--pub" in proc.stderr
    subprocess.run([sys.executable, "-m", "tools", "keys", "new", "--out", str(tmp_path)], check=True,
                   capture_output=True, timeout=60)
    other = next(tmp_path.glob("*.pub"))
    proc = subprocess.run([*cmd, "--pub", str(other)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "signature does not verify" in proc.stderr


def test_the_cli_default_timeout_is_long_enough_at_the_rc_trucks_speed(greedy_bundle: tuple[Path, Path, Path]) -> None:
    """At speed-up 1 a decision step takes 2 s: the default timeout is counted in decision steps, not seconds."""
    bundle, _, pub = greedy_bundle
    cmd = [sys.executable, "-m", "tools", "sim", "--bundle", str(bundle), "--pub", str(pub), "--lockstep", "1",
           "--speedup", "1", "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run,) = json.loads(proc.stdout)["runs"]
    assert run["finished"] and run["sim_s"] > 180.0, run  # past the old fixed 180 s default


@pytest.mark.parametrize(("args", "message"), [(["--speedup", "0"], "--speedup: must be in 0.1..50"),
                                               (["--speedup", "nan"], "--speedup: must be in 0.1..50"),
                                               (["--timeout", "-5"], "--timeout: must be > 0 s"),
                                               (["--lockstep", "1", "--timeout", "0"], "--timeout: must be > 0 s"),
                                               (["--fix-dropout", "-1"], "--fix-dropout: must be a probability"),
                                               (["--lockstep", "1", "--fix-dropout", "1.5"], "--fix-dropout: must be"),
                                               (["--lockstep", "1", "--stall-ms", "100", "--stall-target", "world"],
                                                "--stall-target world: not with --lockstep"),
                                               (["--lockstep", "1", "--stall-ms", "-1"], "--stall-ms: must be in"),
                                               (["--lockstep", "1", "--keep", "k"], "--keep: not with --lockstep"),
                                               (["--lockstep", "1", "--runtime-python", sys.executable],
                                                "--runtime-python: not with --lockstep"),
                                               (["--runtime-python", "/nonexistent/python"],
                                                "--runtime-python: cannot run '/nonexistent/python'")])
def test_the_cli_refuses_bad_options_in_one_line_before_starting_anything(greedy_bundle: tuple[Path, Path, Path],
                                                                          args: list[str], message: str) -> None:
    bundle, _, pub = greedy_bundle
    proc = subprocess.run([sys.executable, "-m", "tools", "sim", "--bundle", str(bundle), "--pub", str(pub), *args],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("coophaul sim: error: ") and message in lines[0]


def test_a_truck_back_on_the_road_under_stalls_is_not_sent_off_it_again_by_a_stale_gear(
        actors: list[OnnxActor]) -> None:
    """Greedy seed 47 under 150 ms stalls: a truck north of J2 went round between reversing off the map and
    the road return for the rest of the run (1 of 8 loads), its move's gear kept from where it began."""
    r = run_lockstep(SITE, actors, seed=47, stall_ms=150.0, stall_every_s=0.6, timeout_s=180.0)
    assert r.finished and r.decision_steps <= 110, r.as_dict()
