"""The fleet in lockstep: real runtimes, real firmware logic, real ONNX actors, one simulated clock.

Deterministic (the same seed gives the same run), so it pins what the SIL can only sample: the
greedy imitation must bring the swarm home from every seed without a separation violation, and a
run replays exactly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.firmware import FirmwareConfig
from firmware_sim.lockstep import run_lockstep
from onboard.contract.site import load_site
from onboard.decider.decision import Decision
from onboard.decider.policy import OnnxActor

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


def test_the_decision_taken_after_the_send_is_the_decision_of_its_tick_bit_for_bit(actors: list[OnnxActor]) -> None:
    """Each tick sends its command, then answers the decision request it took (a snapshot of that tick), and the
    answer drives from the next tick. The answer is a function of the snapshot and of the Decider's own belief
    alone: a fresh Decider fed the same requests in the same order gives every decision again, the observation
    to the last bit, the action, the waiting spot and the task events."""
    from onboard.control.drive_profile import DriveProfile
    from onboard.decider.decider import Decider

    taken: list[list[Decision]] = [[] for _ in range(SITE.n_trucks)]
    r = run_lockstep(SITE, actors, seed=3, timeout_s=30.0, on_decision=lambda i, d: taken[i].append(d))
    assert r.delivered > 0 and r.decisions == sum(map(len, taken)) > 20, r.as_dict()
    for i, decisions in enumerate(taken):
        replay = Decider(SITE, i, OnnxActor(actors[i].path), DriveProfile(SITE, speedup=6.0))
        for d in decisions:
            again = replay.decide(d.request)
            assert again.obs is not None and d.obs is not None and again.obs.tobytes() == d.obs.tobytes()
            assert (again.action, again.held, again.hold_spot, again.event) == (d.action, d.held, d.hold_spot, d.event)


def test_each_trucks_time_adds_up_to_the_runs_by_its_parts(actors: list[OnnxActor]) -> None:
    """Every tick of every truck is in one part of its time (firmware_sim.pace): driving, slowing, capped, ...,
    stalled. The parts add up to the run's simulated time, with stalls and without."""
    from firmware_sim.pace import PARTS

    for r in (run_lockstep(SITE, actors, seed=5), run_lockstep(SITE, actors, seed=5, stall_ms=150.0, timeout_s=60.0)):
        assert len(r.time_s) == SITE.n_trucks, r.as_dict()
        for parts in r.time_s:
            assert set(parts) <= set(PARTS) and all(v > 0.0 for v in parts.values()), parts
            assert sum(parts.values()) == pytest.approx(r.sim_s, abs=0.01), (parts, r.sim_s)
            assert parts["driving"] > 0.3 * r.sim_s  # most of it driving at nominal speed
        assert (r.stalls > 0) == any("stalled" in parts for parts in r.time_s)


@pytest.mark.parametrize("seed", range(6))
def test_the_greedy_swarm_finishes_from_every_seed_without_a_violation(actors: list[OnnxActor], seed: int) -> None:
    r = run_lockstep(SITE, actors, seed=seed)
    assert r.finished and r.delivered == SITE.task.target_loads, r.as_dict()
    assert r.collisions == 0 and r.min_distance_m >= 0.6, r.as_dict()
    assert r.decision_steps <= 100, r.as_dict()  # the environment's greedy dispatcher needs 69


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
    # a stalled runtime's firmware drives on its last command for up to the 0.2 s watchdog: a run may dip a little
    # under the 0.6 m separation (README, known gaps), not far
    assert a.finished and a.min_distance_m >= 0.55, a.as_dict()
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
