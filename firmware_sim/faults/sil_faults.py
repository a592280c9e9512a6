"""A fault row in a real SIL: the taps (:mod:`.tap`) on the wire, the kills and the signals from here.

:class:`FaultSil` is a :class:`~firmware_sim.sil.Sil` that leads every runtime's links through a tap (over CAN one
tap per runtime between it and the slcan hub; over MAVLink one UDP relay for the fleet, each runtime on a port
offset of its own), starts the row's fault a random few seconds after every runtime is operating (SIGUSR1 to the
tap, or kill -9 of a runtime), and times the trucks' brakes and their recovery from the drive changes the taps
report, on the wall clock.
"""

from __future__ import annotations

import contextlib
import json
import random
import signal
import subprocess
import sys
import time
from dataclasses import replace
from typing import Any

from firmware_sim.faults.lockstep_faults import (
    AFTER_KILL_S,
    HEAD_ON_GAP_M,
    HEAD_ON_SPEED,
    ONSET_S,
    STALL_EVERY_S,
    approach_speeds,
)
from firmware_sim.faults.outcome import FaultRun
from firmware_sim.faults.rows import INJECTS, KILLS, PEER_FAULTS, WINDOWED, FaultRow
from firmware_sim.sil import REPO, Sil, SilConfig, SilError, _env, _reap
from firmware_sim.world import floor_mm
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import BicycleState
from onboard.links.mavlink_link import MavlinkPorts, free_port_offset

TAP_START_S = 20.0
HEAD_ON_WAIT_S = 40.0


def _ports(offset: int, trucks: int) -> set[int]:
    p = MavlinkPorts().shifted(offset)
    return {p.gcs, *(p.firmware(t) for t in range(trucks)), *(p.peer(t) for t in range(trucks))}


def disjoint_offsets(world: int, trucks: int, rng: random.Random) -> list[int]:
    """A port offset per runtime whose ports clash with no other runtime's nor the world's, all free now."""
    taken = _ports(world, trucks)
    out: list[int] = []
    while len(out) < trucks:
        off = free_port_offset(trucks, rng)
        mine = _ports(off, trucks)
        if not mine & taken:
            out.append(off)
            taken |= mine
    return out


class FaultSil(Sil):
    """One SIL run of one fault row."""

    def __init__(self, config: SilConfig, row: FaultRow, seed: int, progress: Any = None) -> None:
        if row.kind == "stall":
            config = replace(config, stall_ms=row.value, stall_every_s=STALL_EVERY_S, stall_seed=seed)
        if row.kind == "fix_dropout":
            config = replace(config, fix_dropout=row.value)
        super().__init__(config, progress)
        self.row, self.seed = row, seed
        self.rng = random.Random(f"coophaul-faults-sil-{row.name}-{seed}")
        self.victim = self.rng.randrange(self.n)
        self.taps: list[subprocess.Popen[bytes]] = []
        self.drives: dict[int, list[tuple[float, bool]]] = {i: [] for i in range(self.n)}
        self.fault_wall: float | None = None
        self.head_on: bool | None = None
        self.approach: tuple[float, float] | None = None

    # ------------------------------------------------------------------ the taps

    def _tap(self, args: list[str], name: str) -> dict[str, Any]:
        proc = subprocess.Popen([sys.executable, "-m", "firmware_sim.faults.tap", *args], stdout=subprocess.PIPE,
                                stderr=self._log(name), env=_env(), cwd=REPO, stdin=subprocess.DEVNULL)
        self.taps.append(proc)
        assert proc.stdout is not None
        first = proc.stdout.readline()
        if not first:
            raise SilError(f"the fault tap {name} did not start (log: {self.dir / (name + '.log')})")
        self._thread(lambda: self._read_tap(proc), f"sil-{name}")
        return dict(json.loads(first))

    def _read_tap(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            with contextlib.suppress(ValueError, KeyError):
                e = json.loads(raw)
                self.drives[int(e["truck"])].append((float(e["t"]), bool(e["moving"])))

    def _fault_args(self, windowed_here: bool) -> list[str]:
        row = self.row
        kind = row.kind if (row.kind in ("loss", "latency") or windowed_here) else "none"
        return ["--kind", kind, "--value", str(row.value), "--window-s", str(row.window_s), "--seed", str(self.seed)]

    def wire_runtimes(self, link_args: list[list[str]]) -> list[list[str]]:
        if self.config.link == "can":
            out = []
            for i, args in enumerate(link_args):
                k = args.index("--can-channel") + 1
                tap = self._tap(["can", "--upstream", args[k], "--truck", str(i),
                                 *self._fault_args(i == self.victim)], f"tap_{i}")
                out.append([*args[:k], str(tap["channel"]), *args[k + 1:]])
            return out
        offsets = disjoint_offsets(self.port_offset, self.n, self.rng)
        self._tap(["mavlink", "--trucks", str(self.n), "--world-offset", str(self.port_offset), "--offsets",
                   ",".join(map(str, offsets)), "--key", str(self.dir / "fleet.key"), "--truck", str(self.victim),
                   *self._fault_args(True)], "tap")
        return [[*args[:args.index("--port-offset") + 1], str(off), *args[args.index("--port-offset") + 2:]]
                for args, off in zip(link_args, offsets, strict=True)]

    def close(self) -> None:
        for p in self.taps:
            if p.poll() is None:
                with contextlib.suppress(OSError):
                    p.terminate()
                _reap(p)
            if p.stdout is not None:
                p.stdout.close()
        super().close()

    # ------------------------------------------------------------------ the run

    def _start_fault(self) -> None:
        self.fault_wall = time.time()
        trucks = self.world_status.get("trucks") or []
        if self.row.kind in KILLS:
            if len(trucks) == self.n:
                survivor = next(i for i in range(self.n) if i != self.victim)
                va, vb, gap = approach_speeds(*(self._state(trucks[i]) for i in (survivor, self.victim)))
                self.approach = (va + vb, gap)
            self.kill_truck(self.victim)
        elif self.row.kind in WINDOWED | INJECTS:
            tap = self.taps[self.victim] if self.config.link == "can" else self.taps[0]
            tap.send_signal(signal.SIGUSR1)

    @staticmethod
    def _state(t: dict[str, Any]) -> BicycleState:
        return BicycleState(float(t["x_m"]), float(t["y_m"]), float(t["heading_rad"]), float(t["speed_mps"]))

    def _head_on_now(self, nominal: float, late: bool) -> bool:
        trucks = self.world_status.get("trucks") or []
        if len(trucks) != self.n:
            return False
        least = HEAD_ON_SPEED * nominal
        for a in range(self.n):
            for b in range(a):
                va, vb, gap = approach_speeds(self._state(trucks[a]), self._state(trucks[b]))
                if not HEAD_ON_GAP_M[0] <= gap <= HEAD_ON_GAP_M[1]:
                    continue
                if va >= least and vb >= least:
                    self.head_on, self.victim = True, self.rng.choice((a, b))
                    return True
                if late and max(va, vb) >= least:
                    self.head_on, self.victim = False, (b if va >= vb else a)
                    return True
        return False

    def run_fault(self) -> FaultRun:
        """Run the row: the fault when it is due, then to the task's end, the timeout, or a kill's aftermath. A
        process that fails (a runtime that exits) ends the run, and the outcome says why."""
        t0 = time.monotonic()
        onset: list[float] = []
        error = None
        try:
            self._run_fault(t0, onset)
        except SilError as exc:
            error = str(exc)
        self.stop()
        run = self._outcome(onset[0] if onset else None, t0)
        if error is not None:
            run.notes["error"] = error
        return run

    def _run_fault(self, t0: float, onset: list[float]) -> None:
        cfg, row = self.config, self.row
        remaining = lambda: cfg.timeout_s - (time.monotonic() - t0)  # noqa: E731
        finished = lambda: bool(self.world_status.get("finished"))  # noqa: E731
        onset_mono: float | None = None
        if row.kind in KILLS | WINDOWED | INJECTS:
            self.wait_until(lambda: self.t_operating is not None, remaining(), "waiting to operate")
            if self.t_operating is not None:
                if row.kind == "kill_runtime_headon":
                    nominal = DriveProfile(self.site, speedup=cfg.speedup).follower.nominal_speed_mps
                    start = self.t_operating

                    def due() -> bool:
                        return self._head_on_now(nominal, time.monotonic() - start > HEAD_ON_WAIT_S)
                    self.wait_until(lambda: due() or finished(), remaining(), "waiting for a head-on approach")
                else:
                    at = self.t_operating + self.rng.uniform(*ONSET_S)
                    self.wait_until(lambda: time.monotonic() >= at or finished(), remaining(), "waiting for the fault")
                if not finished() and remaining() > 0:
                    onset_mono = time.monotonic()
                    onset.append(onset_mono)
                    self._start_fault()
        if row.kind in KILLS and onset_mono is not None:
            self.wait_until(lambda: time.monotonic() >= onset_mono + AFTER_KILL_S, remaining(), "after the kill")
        else:
            if self.wait_until(finished, remaining(), f"fault {row.name}"):
                self.wait_until(lambda: all((self.summary(i) or {}).get("task_done") for i in range(self.n)
                                            if i not in self.killed), 3.0, "runtimes finishing")

    def _outcome(self, onset_mono: float | None, t0: float) -> FaultRun:
        res = self.result()
        row = self.row
        concerned = [self.victim] if row.kind == "kill_firmware" else \
            [i for i in range(self.n) if i != self.victim] if row.kind in PEER_FAULTS else []
        brake = recovery = None
        if self.fault_wall is not None and concerned:
            brakes, back = [], []
            end = self.fault_wall + row.window_s if row.kind in WINDOWED else None
            for i in concerned:
                events = self.drives[i]
                before = [m for t, m in events if t <= self.fault_wall]
                if before and before[-1]:  # moving at the fault: until its first stopped command
                    stops = [t for t, m in events if t > self.fault_wall and not m]
                    brakes.append(stops[0] - self.fault_wall if stops else None)
                else:
                    brakes.append(0.0)  # standing, or braking already
                if end is not None:
                    moves = [t for t, m in events if t > end and m]
                    back.append(moves[0] - end if moves else None)
            brake = None if not brakes or None in brakes else round(max(b for b in brakes if b is not None), 3)
            recovery = None if not back or None in back else round(max(b for b in back if b is not None), 3)
        counted = [int(r.get("delivered") or 0) for r in res["runtimes"]]
        sums = [self.summary(i) or {} for i in range(self.n)]
        truth = res["world"].get("trucks") or [{} for _ in range(self.n)]
        in_flight = sum(bool(s.get("loaded") and s.get("in_service") and t.get("loaded") is False)
                        for s, t in zip(sums, truth, strict=False))
        approach = self.approach
        return FaultRun(
            row=row.name, mode="sil", link=self.config.link, seed=self.seed, finished=bool(res["finished"]),
            delivered=int(res["loads_delivered"]), target_loads=int(res["target_loads"]), counted=counted,
            collisions=int(res["collisions"]), min_distance_m=res["min_distance_m"],
            run_s=round(time.monotonic() - t0, 2),
            fault_at_s=None if onset_mono is None or self.t_operating is None else round(onset_mono - t0, 2),
            brake_s=brake, recovery_s=recovery, in_flight=in_flight, head_on=self.head_on,
            closing_mps=None if approach is None else round(approach[0], 2),
            gap_m=None if approach is None else floor_mm(approach[1]),
            notes={"victim": self.victim if row.kind in KILLS | WINDOWED | INJECTS else None,
                   "vetoes": res["vetoes"], "stalls": (res.get("stalls") or {}).get("count"),
                   "rejected": {i: {k: v.get("rejected") for k, v in s.items()}
                                for i, s in res["link_stats"]["runtimes"].items()},
                   "late_ticks": res["world"].get("late_ticks")})


def run_row_sil(config: SilConfig, row: FaultRow, seed: int, progress: Any = None) -> FaultRun:
    """One SIL run of ``row``, every process (the taps included) cleaned up."""
    with FaultSil(config, row, seed, progress) as sil:
        return sil.run_fault()

