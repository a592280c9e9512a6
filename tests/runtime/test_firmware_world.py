"""The simulated firmware's own safety rules and the world's service and separation bookkeeping."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.firmware import FirmwareConfig, TruckFirmware
from firmware_sim.server import WorldServer
from firmware_sim.world import World
from onboard.contract.messages import ArmCommand, DriveCommand, EStop
from onboard.contract.site import load_site
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import BicycleState

SITE = load_site("default")
REPO = Path(__file__).resolve().parents[2]
GO = DriveCommand(truck=0, speed_mps=0.5, steer_rad=0.0, enable=True)


def drive(world: World, fw: TruckFirmware, t0: float, seconds: float, command: DriveCommand | None = GO) -> float:
    """Step the world for ``seconds`` while commands keep coming (or not, with None); returns the end time."""
    t = t0
    while t < t0 + seconds:
        if command is not None:
            fw.on_message(command, t)
        world.step([fw.applied(t), DriveCommand(1, 0.0, 0.0, False)], 0.01)
        t += 0.01
    return t


@pytest.fixture
def world_fw() -> tuple[World, TruckFirmware]:
    return World(SITE, DriveProfile(SITE)), TruckFirmware(0, config=FirmwareConfig(outlier_probability=0.0))


def test_controls_are_off_until_armed(world_fw: tuple[World, TruckFirmware]) -> None:
    world, fw = world_fw
    drive(world, fw, 0.0, 1.0)
    assert world.trucks[0].odometer_m == 0.0
    fw.on_message(ArmCommand(0, True), 1.0)
    drive(world, fw, 1.0, 1.0)
    assert world.trucks[0].odometer_m > 0.2


def test_watchdog_brakes_when_commands_stop(world_fw: tuple[World, TruckFirmware]) -> None:
    world, fw = world_fw
    fw.on_message(ArmCommand(0, True), 0.0)
    t = drive(world, fw, 0.0, 1.0)
    assert world.trucks[0].state.speed_mps > 0.4
    t = drive(world, fw, t, 0.15, command=None)  # within the watchdog: still driving
    assert fw.applied(t) == GO
    t = drive(world, fw, t, 0.6, command=None)
    assert world.trucks[0].state.speed_mps == 0.0 and fw.watchdog_trips == 1


def test_estop_latches_per_source(world_fw: tuple[World, TruckFirmware]) -> None:
    world, fw = world_fw
    fw.on_message(ArmCommand(0, True), 0.0)
    fw.on_message(EStop(source=7, engaged=True), 0.0)
    drive(world, fw, 0.0, 1.0)
    assert world.trucks[0].odometer_m == 0.0
    fw.on_message(EStop(source=3, engaged=False), 1.0)  # another source cannot release it
    assert fw.estop and fw.applied(1.0).enable is False
    fw.on_message(EStop(source=7, engaged=False), 1.0)
    fw.on_message(GO, 1.0)
    assert not fw.estop and fw.applied(1.0) == GO


def test_position_fixes_are_noisy_with_outliers_and_dropout() -> None:
    fw = TruckFirmware(0, config=FirmwareConfig(outlier_probability=0.1, fix_dropout=0.2), seed=3)
    truth = BicycleState(2.0, 1.0, 0.0)
    fixes = [fw.fix(truth) for _ in range(2000)]
    got = [f for f in fixes if f is not None]
    assert 0.15 < 1 - len(got) / 2000 < 0.25
    err = sorted(math.hypot(f.x_m - 2.0, f.y_m - 1.0) for f in got)
    assert err[len(err) // 2] < 0.05  # typical fix: centimetres
    far = sum(e > 0.9 for e in err) / len(err)
    assert 0.05 < far < 0.15  # outliers: 1-2 map units off


def test_the_excavator_loads_a_truck_that_stands_there_long_enough() -> None:
    profile = DriveProfile(SITE, speedup=8.0)
    world = World(SITE, profile)
    lx, ly = SITE.graph.cell_xy[SITE.node_index["L"]] * SITE.scale_m
    world.trucks[1].state = BicycleState(float(lx) + 0.1, float(ly), math.pi)
    stop = [DriveCommand(0, 0.0, 0.0, False), DriveCommand(1, 0.0, 0.0, False)]
    world.step(stop, world.load_need_s * 0.9)
    assert not world.trucks[1].loaded
    world.step(stop, world.load_need_s * 0.2)
    assert world.trucks[1].loaded and [e.kind for e in world.events] == ["loaded"]
    assert world.load_need_s < SITE.task.load_steps * profile.step_s  # served before its own count lets it go


def test_separation_violations_are_counted_once_per_approach() -> None:
    world = World(SITE, DriveProfile(SITE))
    world.trucks[0].state = BicycleState(3.0, 0.0, 0.0)
    world.trucks[1].state = BicycleState(3.5, 0.0, math.pi)
    stop = [DriveCommand(0, 0.0, 0.0, False), DriveCommand(1, 0.0, 0.0, False)]
    for _ in range(5):
        world.step(stop, 0.01)
    assert world.collisions == 1 and world.min_distance_m == pytest.approx(0.5)


class _Queued:
    """A stand-in firmware link for the server's drain: hands out what the test queued (unit test of one function)."""

    def __init__(self) -> None:
        self.queued: list[DriveCommand | ArmCommand] = []

    def recv_queued(self, limit: int) -> list[DriveCommand | ArmCommand]:
        out, self.queued = self.queued[:limit], self.queued[limit:]
        return out


def _server() -> tuple[WorldServer, _Queued]:
    world = World(SITE, DriveProfile(SITE))
    fws = [TruckFirmware(i, config=FirmwareConfig(outlier_probability=0.0)) for i in range(2)]
    links = [_Queued(), _Queued()]
    server = WorldServer(world, fws, links, out=io.StringIO())  # type: ignore[arg-type]
    links[0].queued.append(ArmCommand(0, True))
    t = 0.0
    for _ in range(100):  # a second at full speed, one command per 10 ms tick
        links[0].queued.append(GO)
        server._advance(t, t + 0.01)
        t += 0.01
    return server, links[0]


def test_a_backlog_of_commands_is_replayed_in_order_not_the_last_one_for_the_whole_gap() -> None:
    """The world process stood 100 ms; meanwhile the runtime braked four times, then let go again."""
    server, link = _server()
    v0 = server.world.trucks[0].state.speed_mps
    assert v0 > 0.45
    brake = DriveCommand(0, 0.0, 0.0, enable=False)
    link.queued += [brake, brake, brake, brake, GO]
    server._advance(1.0, 1.1)
    replayed = server.world.trucks[0].state.speed_mps
    assert server.backdated == 4
    assert replayed < v0 - 0.05  # braked for most of the gap

    server, link = _server()  # the same gap with the last command standing for all of it
    link.queued += [GO]
    server._advance(1.0, 1.1)
    assert server.world.trucks[0].state.speed_mps == pytest.approx(v0, abs=0.01) and server.backdated == 0


def test_in_the_steady_state_a_command_acts_from_the_drain_on() -> None:
    server, link = _server()
    x0 = server.world.trucks[0].odometer_m
    link.queued += [DriveCommand(0, 0.0, 0.0, enable=False)]
    server._advance(1.0, 1.01)
    assert server.backdated == 0
    assert server.world.trucks[0].odometer_m - x0 < 0.01 * 0.5  # already braking over this tick


def _world_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware_sim", "--can-interface", "virtual", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.mark.parametrize(("args", "message"), [
    (["--physics-hz", "0"], "--physics-hz: must be in 50..1000 (the firmware reports at 50 Hz), got 0"),
    (["--physics-hz", "-5"], "--physics-hz: must be in 50..1000"),
    (["--physics-hz", "nan"], "--physics-hz: must be in 50..1000"),
    (["--status-every", "0"], "--status-every: must be a finite number >= 0.1 s, got 0"),
    (["--status-every", "-1"], "--status-every: must be a finite number >= 0.1 s, got -1"),
    (["--max-seconds", "-1"], "--max-seconds: must be a finite number > 0, got -1"),
    (["--max-seconds", "0"], "--max-seconds: must be a finite number > 0, got 0"),
    (["--can-channels", "a,b,c"], "--can-channels: need one channel per truck (2), got 3"),
    (["--can-interface", "slcan", "--can-channels", "a,b,c"], "--can-channels: need one channel per truck (2), got 3"),
])
def test_world_cli_bad_options_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    proc = _world_cli(*args, cwd=tmp_path)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout[:300]
    assert len(lines) == 1 and lines[0].startswith(f"firmware_sim: error: {message}"), proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_world_cli_until_done_cut_short_by_max_seconds_exits_1(tmp_path: Path) -> None:
    """Asked to go until done, a world stopped unfinished at --max-seconds says so in its exit code; a plain
    --max-seconds run (how a timed run ends) exits 0. Both final lines say why they stopped."""
    for extra, code in ((["--until-done"], 1), ([], 0)):
        proc = _world_cli("--max-seconds", "0.3", *extra, cwd=tmp_path)
        final = json.loads(proc.stdout.splitlines()[-1])
        assert proc.returncode == code, proc.stderr
        assert final["event"] == "final" and final["stopped"] == "max_seconds" and final["finished"] is False
    help_text = _world_cli("--help", cwd=tmp_path).stdout
    assert "Exit codes: 0," in help_text and "1, with --until-done" in " ".join(help_text.split())
