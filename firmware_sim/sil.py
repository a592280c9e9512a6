"""Software-in-the-loop: the world process, one real runtime process per truck, and the wire between them.

:class:`Sil` installs the bundle into a bundle root per truck (verified, as ``coophaul flash``
would), then starts

* for CAN, the slcan hub (``python -m onboard.links.slcan_hub``): one pty per firmware, per
  runtime, and one for the SIL's own monitor — one shared bus, as on the trucks;
* the world (``python -m firmware_sim``), serving every truck's firmware link;
* one ``python -m onboard.runtime`` per truck, each with its own root, key and summary file;
* a monitor link of its own (a ground station), which sees every TruckState and can send e-stops.

It runs until the world reports the target loads delivered (ground truth) or the timeout, stops
every runtime with SIGTERM (each brakes, disarms and writes its summary), then the world, then
the hub — on success, timeout, error or Ctrl-C alike — and reports one JSON-able dict.
Everything binds to 127.0.0.1 or is a pty; nothing leaves the machine.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import json
import os
import queue
import random
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.bundle import (
    MANIFEST,
    SIGNATURE,
    BundleError,
    file_entry,
    install_bundle,
    read_manifest,
    write_manifest,
)
from onboard.contract.messages import OPERATOR_ESTOP_SOURCE, EStop, TruckState
from onboard.contract.site import Site, load_site
from onboard.errors import CoophaulError
from onboard.links.base import Link, Role

REPO = Path(__file__).resolve().parents[1]
OPERATOR_SOURCE = OPERATOR_ESTOP_SOURCE  # the e-stop source of the SIL's ground station
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 8.0
WORLD_TAIL, WORLD_TAIL_LINES = "world_tail.jsonl", 240  # the world's last status lines (2 min at its 2 Hz), kept


class SilError(CoophaulError):
    """A SIL run could not start or one of its processes failed; the message names which."""


@dataclass(frozen=True)
class SilConfig:
    """One SIL run."""

    bundle: Path
    """An exported bundle (``coophaul export``)."""
    site: str = "default"
    link: str = "can"
    """``can`` (slcan hub over ptys) or ``mavlink`` (signed MAVLink 2 on 127.0.0.1)."""
    trucks: int | None = None
    """Must equal the site's trucks (every runtime expects all its peers); None takes the site's."""
    pub: Path | None = None
    """The bundle's signing.pub. Without it the SIL re-signs a copy with a throwaway key (after checking
    the copy's hashes against its manifest), so the trucks still verify what they run."""
    timeout_s: float = 180.0
    speedup: float = 6.0
    """Drive profile speed-up for the world and every runtime (see :mod:`onboard.control.drive_profile`). At 6 a
    decision step is 0.33 s on the default site; at 8 (0.25 s) the 10 Hz peer states trail a 4 m/s truck
    by up to 0.4 m, and the ground-truth separation was seen to dip below 0.6 m in about one run in four."""
    port_offset: int | None = None
    """MAVLink port shift; None picks a free range (0 means the DESIGN.md ports)."""
    fix_dropout: float = 0.0
    """Chance that a position fix is lost."""
    workdir: Path | None = None
    """Keep roots, logs and summaries here; None uses a temporary directory removed afterwards."""
    stop_when_finished: bool = True
    """Stop once the target loads are delivered; False runs until the timeout (the bench's jitter run)."""
    stall_ms: float = 0.0
    """Stall the truck runtimes: every ``stall_every_s`` (0.5-1.5x, at random) one runtime, drawn at random,
    is stopped (SIGSTOP) for this long and then continued — as when the truck's computer hiccups (a busy
    core, a page-fault storm). Its firmware meanwhile drives on the last command until the watchdog. 0: none."""
    stall_every_s: float = 0.6
    stall_target: str = "runtimes"
    """What stalls: ``runtimes`` (a truck's computer), ``world`` (the simulator: its trucks drive on meanwhile,
    a backlog of commands is replayed afterwards) or ``all`` (one of them at random)."""
    stall_seed: int = 0
    monitor: bool = False
    """Open a ground-station link of the SIL's own (needed for :meth:`Sil.estop`). Off by default: decoding
    every frame of the bus costs the SIL a sixth of a core that the trucks' real-time loops can use."""
    ros_monitor: bool = False
    """Also run the ROS 2 monitor (``coophaul monitor``, :mod:`tools.monitor`) as a process of its own on its own
    link: one more slcan hub port, or the ground-station port (then without the SIL's own ``monitor``)."""
    ros_record: Path | None = None
    """With ``ros_monitor``: the MCAP file it records into."""
    ros_estop: bool = False
    """With ``ros_monitor``: it also takes e-stops from ``/fleet/estop`` (``coophaul monitor --estop``)."""
    runtime_args: tuple[str, ...] = ()
    """More options for every truck runtime (``python -m onboard.runtime --help``), e.g. ``("--spin-ms", "0")``."""
    runtime_python: str | None = None
    """The interpreter the truck runtimes run in; None, this one (this checkout's code). The python of a truck's
    install (``tools/setup.sh --onboard``) runs what a truck runs: that install's own copy of ``onboard``,
    started outside this checkout with no PYTHONPATH of ours."""


def _reap(proc: subprocess.Popen[bytes]) -> None:
    """Wait for ``proc`` to end after its SIGTERM; SIGKILL it if that takes longer than ``STOP_TIMEOUT_S``."""
    try:
        proc.wait(STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _absolute_paths(config: SilConfig) -> SilConfig:
    """``config`` with its paths made absolute: a site file given by a relative path included."""
    site = str(Path(config.site).absolute()) if Path(config.site).is_file() else config.site
    return dataclasses.replace(
        config, site=site, bundle=config.bundle.absolute(),
        pub=None if config.pub is None else config.pub.absolute(),
        workdir=None if config.workdir is None else config.workdir.absolute(),
        ros_record=None if config.ros_record is None else config.ros_record.absolute())


def resign_copy(bundle: Path, dest: Path, keydir: Path) -> Path:
    """Copy ``bundle`` to ``dest`` and sign it with a new key; returns that key's public half (PEM file).

    The copy's files must match the hashes its manifest lists: re-signing vouches for nothing new.
    """
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    manifest = read_manifest(bundle)
    shutil.copytree(bundle, dest)
    for name, entry in manifest["files"].items():
        path = dest / name
        if not path.is_file() or file_entry(path) != {"sha256": entry["sha256"], "size": entry["size"]}:
            raise BundleError(f"{bundle}: {name} does not match its manifest (file changed or corrupt)")
    (dest / MANIFEST).unlink()
    (dest / SIGNATURE).unlink()
    body = {k: v for k, v in manifest.items() if k not in ("format", "kind", "key_id", "files")}
    key = Ed25519PrivateKey.generate()
    write_manifest(dest, body, key)
    pub = keydir / "sil-signing.pub"
    pub.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                  serialization.PublicFormat.SubjectPublicKeyInfo))
    return pub


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def installed_env() -> dict[str, str]:
    """The environment for a process of an interpreter's own install: this one's, without a PYTHONPATH (which
    would put this checkout's code first)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


@functools.lru_cache(maxsize=8)  # the bench checks before its first timing, the SIL again before its runtimes
def installed_python(python: str, option: str = "--runtime-python") -> str:
    """``python`` as an absolute path, once it has been seen to import its own installed onboard runtime (run
    outside this checkout, with no PYTHONPATH); else a one-line :class:`SilError` naming ``option``."""
    found = shutil.which(python) if os.sep not in python else python
    path = str(Path(found).absolute()) if found else python
    try:
        done = subprocess.run([path, "-c", "import onboard.runtime.loop"], capture_output=True, text=True,
                              env=installed_env(), cwd=tempfile.gettempdir(), timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SilError(f"{option}: cannot run {python!r} ({getattr(exc, 'strerror', None) or exc})") from None
    if done.returncode != 0:
        raise SilError(f"{option}: {python!r} has no onboard runtime installed (tools/setup.sh --onboard VENV "
                       "makes a truck's install)")
    return path


def _compact_stats(stats: dict[str, Any]) -> dict[str, Any]:
    """Link stats without the zero reject counters."""
    out = dict(stats)
    if isinstance(out.get("rejected"), dict):
        out["rejected"] = {k: v for k, v in out["rejected"].items() if v}
    return out


class Sil:
    """One SIL run; use as a context manager so every process is cleaned up whatever happens."""

    def __init__(self, config: SilConfig, progress: Callable[[str], None] | None = None) -> None:
        config = _absolute_paths(config)  # the processes start in the repository root, not in the caller's directory
        self.config = config
        self.say = progress or (lambda _msg: None)
        self.site: Site = load_site(config.site)
        n = self.site.n_trucks if config.trucks is None else config.trucks
        if n != self.site.n_trucks:
            raise SilError(f"--trucks: site {self.site.name!r} has {self.site.n_trucks} trucks and every runtime "
                           f"waits for all its peers; got {n}")
        if config.stall_target not in ("runtimes", "world", "all"):
            raise SilError(f"--stall-target: must be runtimes, world or all, got {config.stall_target!r}")
        if config.link not in ("can", "mavlink"):
            raise SilError(f"--link: must be can or mavlink, got {config.link!r}")
        if not config.bundle.is_dir():
            raise SilError(f"--bundle: {config.bundle}: no such bundle directory")
        if config.ros_monitor and config.monitor and config.link == "mavlink":
            raise SilError("ros_monitor: over MAVLink it takes the ground-station port, which the SIL's own monitor "
                           "would take too; run one of them")
        if config.ros_record is not None and not config.ros_monitor:
            raise SilError("--record: needs --ros (the ROS 2 monitor records it)")
        if config.workdir is not None and config.workdir.exists():
            if not config.workdir.is_dir():
                raise SilError(f"--keep: not a directory, got {str(config.workdir)!r}")
            if any(config.workdir.iterdir()):
                raise SilError(f"--keep: {str(config.workdir)!r} is not empty; name a new or empty directory")
        if config.runtime_python is not None:
            config = self.config = dataclasses.replace(config, runtime_python=installed_python(config.runtime_python))
        self.n = n
        self._own_dir = config.workdir is None
        self.dir = Path(tempfile.mkdtemp(prefix="coophaul-sil-")) if config.workdir is None else config.workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.hub: subprocess.Popen[bytes] | None = None
        self.world: subprocess.Popen[bytes] | None = None
        self._world_tail: collections.deque[bytes] = collections.deque(maxlen=WORLD_TAIL_LINES)
        self.runtimes: list[subprocess.Popen[bytes] | None] = []
        self.port_offset = 0
        self.signature = ""
        self.bundle_id = ""
        self.world_ready = threading.Event()
        self.world_status: dict[str, Any] = {}
        self.world_final: dict[str, Any] = {}
        self.peer_states: dict[int, TruckState] = {}
        self.monitor: Link | None = None
        self.ros_monitor: subprocess.Popen[bytes] | None = None
        self.ros_summary: dict[str, Any] | None = None  # what the ROS 2 monitor printed when it stopped
        self._monitor_out: queue.Queue[EStop] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self._logs: list[Any] = []
        self.t_start = time.monotonic()
        self.t_operating: float | None = None
        self.t_finished: float | None = None
        self.killed: dict[int, float] = {}
        self.stalls = [0] * n
        self.world_stalls = 0

    # ------------------------------------------------------------------ set-up

    def __enter__(self) -> Sil:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def start(self) -> None:
        cfg, n = self.config, self.n
        self.t_start = time.monotonic()
        pub = cfg.pub
        if pub is None:
            self.say("no --pub: re-signing a copy of the bundle with a throwaway key for this run")
            pub = resign_copy(cfg.bundle, self.dir / "bundle", self.dir)
            bundle, self.signature = self.dir / "bundle", "re-signed for this SIL run (no --pub given)"
        else:
            bundle, self.signature = cfg.bundle, f"verified with {pub}"
        for i in range(n):
            res = install_bundle(bundle, self.dir / f"truck_{i}", i, pub, self.site.sha256)
            self.bundle_id = res.bundle_id
        self.pub = pub
        common = ["--site", cfg.site, "--speedup", str(cfg.speedup)]
        world_args = [sys.executable, "-m", "firmware_sim", *common, "--trucks", str(n), "--link", cfg.link,
                      "--fix-dropout", str(cfg.fix_dropout), "--exit-with-parent", "--verbose"]  # status 2 Hz
        runtime_args: list[list[str]] = []
        monitor_channel: str | None = None
        if cfg.link == "can":
            ports = self._start_hub(2 * n + (1 if cfg.monitor else 0) + (1 if cfg.ros_monitor else 0))
            world_args += ["--can-channels", ",".join(ports[:n])]
            runtime_args = [["--link", "can", "--can-interface", "slcan", "--can-channel", ports[n + i]]
                            for i in range(n)]
            monitor_channel = ports[2 * n] if cfg.monitor else None
            ros_link = ["--link", "can", "--can-interface", "slcan", "--can-channel", ports[-1]]
        else:
            from onboard.links.mavlink_keys import generate_key, save_key

            key = save_key(self.dir / "fleet.key", generate_key())
            from onboard.links.mavlink_link import free_port_offset  # pymavlink only for MAVLink runs

            self.port_offset = free_port_offset(n) if cfg.port_offset is None else cfg.port_offset
            world_args += ["--key", str(key), "--port-offset", str(self.port_offset)]
            runtime_args = [["--link", "mavlink", "--key", str(key), "--port-offset", str(self.port_offset)]
                            for _ in range(n)]
            ros_link = runtime_args[0]
        runtime_args = self.wire_runtimes(runtime_args)
        self.say(f"starting the world and {n} truck runtimes over {cfg.link} (speed-up {cfg.speedup:g})")
        self.world = self._spawn(world_args, "world", pipe_stdout=True)
        self._thread(self._read_world, "sil-world")
        for i in range(n):
            args = [cfg.runtime_python or sys.executable, "-m", "onboard.runtime", "--root",
                    str(self.dir / f"truck_{i}"), "--truck", str(i), "--pub", str(pub), "--summary",
                    str(self.summary_path(i)), "--exit-with-parent", *common, *runtime_args[i], *cfg.runtime_args]
            self.runtimes.append(self._spawn(args, f"truck_{i}", installed=cfg.runtime_python is not None))
        if cfg.monitor:
            self.monitor = self._open_monitor(monitor_channel)
            self._thread(self._run_monitor, "sil-monitor")
        if cfg.ros_monitor:
            # checked where the user named it (coophaul sim): here the monitor replaces it
            extra = [] if cfg.ros_record is None else ["--record", str(cfg.ros_record), "--overwrite"]
            extra += ["--estop"] if cfg.ros_estop else []
            self.ros_monitor = self._spawn([sys.executable, "-m", "tools", "monitor", "--site", cfg.site, "--trucks",
                                            str(n), "--exit-with-parent", "--json", *ros_link, *extra], "ros_monitor",
                                           pipe_stdout=True)
        if cfg.stall_ms > 0.0:
            self._thread(self._run_stalls, "sil-stalls")
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.world_ready.wait(0.2):  # a process that fails at start is reported at once
            self._check_alive()
            if time.monotonic() > deadline:
                raise SilError(f"the world did not start within {START_TIMEOUT_S:g} s (log: {self.dir / 'world.log'})")

    def _start_hub(self, ports: int) -> list[str]:
        self.hub = subprocess.Popen(
            [sys.executable, "-m", "onboard.links.slcan_hub", "--ports", str(ports), "--exit-with-parent"],
            stdout=subprocess.PIPE, stderr=self._log("hub"), env=_env(), cwd=REPO,
        )
        assert self.hub.stdout is not None
        ready, _, _ = select.select([self.hub.stdout], [], [], 30.0)
        line = self.hub.stdout.readline() if ready else b""
        if not line:
            raise SilError(f"the slcan hub did not start (log: {self.dir / 'hub.log'})")
        return list(json.loads(line)["ports"])

    def wire_runtimes(self, link_args: list[list[str]]) -> list[list[str]]:
        """Each runtime's link options (``--can-channel``, ``--port-offset``, ...), once the hub's ports and the world's
        port offset are known and before any runtime starts; a SIL that puts something on the wire (the fault taps
        of :mod:`firmware_sim.faults`) starts it here and returns the options that lead through it."""
        return link_args

    def _log(self, name: str) -> Any:
        f = open(self.dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in close()
        self._logs.append(f)
        return f

    def _spawn(self, args: list[str], name: str, pipe_stdout: bool = False,
               installed: bool = False) -> subprocess.Popen[bytes]:
        """A process of this checkout's code, or, ``installed``, of the interpreter's own install (outside the
        checkout, whose directory ``python -m`` would otherwise put first on the path)."""
        log = self._log(name)
        env, cwd = (installed_env(), self.dir) if installed else (_env(), REPO)
        return subprocess.Popen(args, stdout=subprocess.PIPE if pipe_stdout else log, stderr=log, env=env,
                                cwd=cwd, stdin=subprocess.DEVNULL)

    def _thread(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _read_world(self) -> None:
        assert self.world is not None and self.world.stdout is not None
        for raw in self.world.stdout:
            self._world_tail.append(raw)
            try:
                line = json.loads(raw)
            except ValueError:
                continue
            event = line.get("event")
            if event == "ready":
                self.world_ready.set()
            elif event == "status":
                self.world_status = line
                if line.get("finished") and self.t_finished is None:
                    self.t_finished = time.monotonic()
            elif event == "final":
                self.world_final = line

    def _open_monitor(self, channel: str | None) -> Link:
        if channel is not None:
            from onboard.links.can_link import CanLink

            return CanLink.open("slcan", channel, truck=None, role=Role.MONITOR)
        from onboard.links.mavlink_keys import load_key
        from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts

        ports = MavlinkPorts().shifted(self.port_offset)
        return MavlinkLink.monitor(load_key(self.dir / "fleet.key"), peers=range(self.n), ports=ports)

    def _run_monitor(self) -> None:
        link = self.monitor
        assert link is not None
        while not self._stopping.is_set():
            with contextlib.suppress(queue.Empty):
                while True:
                    with contextlib.suppress(CoophaulError):
                        link.send(self._monitor_out.get_nowait())
            try:
                msg = link.recv(0.05)
            except CoophaulError:
                return
            if isinstance(msg, TruckState):
                self.peer_states[msg.truck] = msg

    # ------------------------------------------------------------------ during the run

    def summary_path(self, truck: int) -> Path:
        return self.dir / f"truck_{truck}.json"

    def summary(self, truck: int) -> dict[str, Any] | None:
        try:
            return json.loads(self.summary_path(truck).read_text())
        except (OSError, ValueError):
            return None

    def estop(self, engaged: bool = True) -> None:
        """Send an e-stop (or its release) from the SIL's ground station to the whole fleet."""
        if self.monitor is None:
            raise SilError("estop: this SIL runs without a monitor link (SilConfig.monitor=False)")
        self._monitor_out.put(EStop(source=OPERATOR_SOURCE, engaged=engaged))

    def kill_truck(self, truck: int) -> None:
        """SIGKILL one truck's runtime: no goodbye, as when its computer dies."""
        proc = self.runtimes[truck]
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5)
            self.killed[truck] = time.time()

    def _run_stalls(self) -> None:
        """Stop and continue random runtimes (:attr:`SilConfig.stall_ms`) until the SIL stops."""
        cfg = self.config
        rng = random.Random(cfg.stall_seed)
        targets = {"runtimes": list(range(self.n)), "world": [-1], "all": list(range(-1, self.n))}[cfg.stall_target]
        while not self._stopping.wait(cfg.stall_every_s * rng.uniform(0.5, 1.5)):
            if self.t_operating is None:
                continue  # start-up is not what is tested
            who = rng.choice(targets)
            proc = self.world if who < 0 else self.runtimes[who]
            if proc is None or proc.poll() is not None:
                continue
            try:
                proc.send_signal(signal.SIGSTOP)
                time.sleep(cfg.stall_ms / 1e3)
            finally:
                with contextlib.suppress(OSError):
                    proc.send_signal(signal.SIGCONT)
            if who < 0:
                self.world_stalls += 1
            else:
                self.stalls[who] += 1

    def _check_alive(self) -> None:
        for name, proc in [("world", self.world), *((f"truck_{i}", p) for i, p in enumerate(self.runtimes)),
                           ("ros_monitor", self.ros_monitor)]:
            if proc is None or proc.poll() is None:
                continue
            if name.startswith("truck_") and int(name[6:]) in self.killed:
                continue
            last = (self.dir / f"{name}.log").read_text(errors="replace").strip().splitlines()
            why = last[-1] if last else "no output"
            raise SilError(f"{name} exited with code {proc.returncode}: {why}")

    def operating(self) -> bool:
        """Every runtime has run unvetoed once (decisions under way)."""
        sums = [self.summary(i) for i in range(self.n)]
        ok = all(s is not None and s.get("operating") for s in sums)
        if ok and self.t_operating is None:
            self.t_operating = time.monotonic()
        return ok

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float, what: str = "") -> bool:
        """Poll ``predicate`` (and the processes' health) until it holds or ``timeout_s`` passes; prints progress."""
        deadline = time.monotonic() + timeout_s
        next_say = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            self._check_alive()
            self.operating()
            if predicate():
                return True
            if time.monotonic() >= next_say:
                next_say = time.monotonic() + 2.0
                self.say(self.progress_line(what))
            time.sleep(0.2)
        return predicate()

    def progress_line(self, what: str = "") -> str:
        st = self.world_status
        sums = [self.summary(i) or {} for i in range(self.n)]
        vetoes: dict[str, int] = {}
        for s in sums:
            for k, v in (s.get("vetoes") or {}).items():
                vetoes[k] = vetoes.get(k, 0) + v
        return (f"sim {time.monotonic() - self.t_start:6.1f} s: delivered {st.get('delivered', 0)}/"
                f"{self.site.task.target_loads}, decisions {[s.get('decisions', 0) for s in sums]}, "
                f"collisions {st.get('collisions', 0)}, vetoes {vetoes or '{}'}" + (f" ({what})" if what else ""))

    def run(self) -> dict[str, Any]:
        """Run the test task to the end or the timeout, stop everything, and return the result."""
        remaining = self.config.timeout_s - (time.monotonic() - self.t_start)
        if self.config.stop_when_finished:
            if self.wait_until(lambda: bool(self.world_status.get("finished")), remaining, "test task"):
                # The world serves half a step sooner than a truck counts its own service: give the runtimes
                # their last decision step (and a summary write) to see the task done too.
                self.wait_until(lambda: all((self.summary(i) or {}).get("task_done") for i in range(self.n)),
                                3.0, "runtimes finishing")
        else:
            self.wait_until(lambda: False, remaining, "running to the timeout")
        self.stop()
        return self.result()

    # ------------------------------------------------------------------ shut-down

    def stop(self) -> None:
        """SIGTERM the ROS 2 monitor (it ends its MCAP file and prints its summary), every runtime (they brake,
        disarm, write their summaries), then the world, then the hub."""
        mon = self.ros_monitor
        if mon is not None and mon.poll() is None:
            mon.send_signal(signal.SIGTERM)
            try:
                out, _ = mon.communicate(timeout=STOP_TIMEOUT_S)
                lines = out.decode(errors="replace").strip().splitlines()
                self.ros_summary = json.loads(lines[-1]) if lines else None
            except (subprocess.TimeoutExpired, ValueError):
                mon.kill()
                mon.wait(5)
        procs = [p for p in self.runtimes if p is not None]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            _reap(p)
        if self.world is not None and self.world.poll() is None:
            self.world.send_signal(signal.SIGTERM)
            _reap(self.world)
        for t in self._threads:
            if t.name == "sil-world":
                t.join(2.0)
        self._stopping.set()

    def close(self) -> None:
        """Make sure nothing is left running; remove the temporary directory."""
        self._stopping.set()
        for p in [self.ros_monitor, *self.runtimes, self.world, self.hub]:  # the monitor first: its MCAP ends whole
            if p is not None and p.poll() is None:
                with contextlib.suppress(OSError):
                    p.terminate()
                _reap(p)
        for t in self._threads:
            t.join(2.0)
        if self.monitor is not None:
            with contextlib.suppress(CoophaulError, OSError):
                self.monitor.close()
            self.monitor = None
        for p in [self.hub, self.world, self.ros_monitor]:
            if p is not None and p.stdout is not None:
                p.stdout.close()
        for f in self._logs:
            f.close()
        self._logs.clear()
        if self._own_dir:
            shutil.rmtree(self.dir, ignore_errors=True)
        elif self._world_tail:
            with contextlib.suppress(OSError):  # ground truth at the end, for whoever reads a kept run
                (self.dir / WORLD_TAIL).write_bytes(b"".join(self._world_tail))

    def result(self) -> dict[str, Any]:
        final = self.world_final or self.world_status
        sums = [self.summary(i) or {} for i in range(self.n)]
        vetoes: dict[str, int] = {}
        for s in sums:
            for k, v in (s.get("vetoes") or {}).items():
                vetoes[k] = vetoes.get(k, 0) + v
        steps = [s.get("decisions_at_done") if s.get("decisions_at_done") is not None else s.get("decisions", 0)
                 for s in sums]
        episode_s = None
        if self.t_finished is not None and self.t_operating is not None:
            episode_s = round(self.t_finished - self.t_operating, 2)
        from onboard.control.drive_profile import DriveProfile

        return {
            "site": self.site.name,
            "link": self.config.link,
            "trucks": self.n,
            "finished": bool(final.get("finished")),
            "decision_steps": max(steps) if steps else 0,
            "decisions_per_truck": steps,
            "wall_s": round(time.monotonic() - self.t_start, 2),
            "episode_s": episode_s,
            "step_s": round(DriveProfile(self.site, speedup=self.config.speedup).step_s, 4),
            "speedup": self.config.speedup,
            "loads_delivered": final.get("delivered", 0),
            "loads_reported": sum(int(s.get("delivered", 0)) for s in sums),
            "target_loads": self.site.task.target_loads,
            "vetoes": vetoes,
            "collisions": final.get("collisions", 0),
            "min_distance_m": final.get("min_distance_m"),
            "closest": final.get("closest"),
            "stalls": {"count": sum(self.stalls) + self.world_stalls, "world": self.world_stalls,
                       "ms": self.config.stall_ms, "every_s": self.config.stall_every_s,
                       "target": self.config.stall_target} if self.config.stall_ms > 0.0 else None,
            "port_offset": self.port_offset if self.config.link == "mavlink" else None,
            "bundle_id": self.bundle_id,
            "signature": self.signature,
            "ros_monitor": self.ros_summary if self.config.ros_monitor else None,
            "runtimes": [{"truck": i, "decisions": s.get("decisions"),
                          "delivered": s.get("delivered"),
                          "jitter_ms": s.get("jitter_ms"), "decision_us": s.get("decision_us"),
                          "tick_us": s.get("tick_us"), "tick_parts_us": s.get("tick_parts_us"),
                          "broadcast_us": s.get("broadcast_us"),
                          "loop_round_trip_ms": s.get("loop_round_trip_ms"),
                          "loop_policy": s.get("loop_policy"),
                          "rss_mb": s.get("rss_mb"), "peak_rss_mb": s.get("peak_rss_mb"),
                          "rss_parts_mb": s.get("rss_parts_mb"), "startup_vetoes": s.get("startup_vetoes"),
                          "forbidden_modules": s.get("forbidden_modules"),
                          "fixes": s.get("fixes"), "send_errors": s.get("send_errors"),
                          "backlog": s.get("backlog"), "stalls": self.stalls[i]} for i, s in enumerate(sums)],
            "link_stats": {
                "runtimes": {str(i): {k: _compact_stats(v) for k, v in (s.get("link_stats") or {}).items()}
                             for i, s in enumerate(sums)},
                "firmware": {k: _compact_stats(v) for k, v in (final.get("link_stats") or {}).items()},
                "monitor": _compact_stats(self.monitor.stats.as_dict()) if self.monitor is not None else None,
            },
            "world": {"events": [e for e in final.get("events", []) if e.get("kind") != "loaded"][-40:],
                      "late_ticks": final.get("late_ticks"), "send_errors": final.get("send_errors"),
                      "backdated": final.get("backdated"),
                      "trucks": final.get("trucks")},
        }


def run_sil(config: SilConfig, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run one SIL to the end and return its result (every process cleaned up)."""
    with Sil(config, progress) as sil:
        return sil.run()
