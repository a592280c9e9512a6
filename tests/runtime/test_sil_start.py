"""The SIL's start: a process that fails at once is reported at once, and bad options in one line before it."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from firmware_sim.sil import Sil, SilConfig, SilError
from firmware_sim.world import floor_mm
from tools.commands.sim import verdict

from .conftest import run_python


def test_a_world_that_refuses_its_options_at_start_is_reported_in_seconds(greedy_bundle: tuple[Path, Path, Path],
                                                                          tmp_path: Path) -> None:
    bundle, _, pub = greedy_bundle
    # the library does not check the port plan (the CLI does): the world and the runtimes refuse it themselves
    config = SilConfig(bundle, link="mavlink", pub=pub, port_offset=70000, workdir=tmp_path / "sil")
    t0 = time.monotonic()
    with pytest.raises(SilError, match=r"exited with code 2: .*--port-offset: must be in"), Sil(config) as sil:
        sil.start()
    assert time.monotonic() - t0 < 20.0  # was the world's whole 60 s start timeout


@pytest.mark.parametrize(("argv", "says"), [
    (["--link", "mavlink", "--port-offset", "70000"], "--port-offset: must be in"),
    (["--keep", "{file}"], "--keep: not a directory"),
    (["--keep", "{full}"], "is not empty; name a new or empty directory"),
])
def test_bad_sim_options_are_refused_in_one_line_before_anything_starts(argv: list[str], says: str, tmp_path: Path,
                                                                        greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, pub = greedy_bundle
    (tmp_path / "afile").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "signing.key").write_text("keep me")
    argv = [a.format(file=tmp_path / "afile", full=tmp_path / "full") for a in argv]
    t0 = time.monotonic()
    proc = run_python(["-m", "tools", "sim", "--bundle", str(bundle), "--pub", str(pub), *argv])
    assert proc.returncode == 2 and says in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and time.monotonic() - t0 < 15.0
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["signing.key"]


def test_the_verdict_says_in_one_line_whether_it_finished_and_how_close_the_trucks_came() -> None:
    result = {"finished": True, "loads_delivered": 8, "target_loads": 8, "link": "can", "decision_steps": 81,
              "wall_s": 35.9, "min_distance_m": floor_mm(0.5996), "collisions": 1}
    line = verdict(result)
    assert line.startswith("finished: 8/8 loads over can in 81 decision steps") and "\n" not in line
    # the world reports distances floored to the mm: one under the 0.6 m limit never reads as 0.600
    assert "closest approach 0.599 m, 1 separation violations" in line
    assert verdict({**result, "finished": False, "loads_delivered": 7}).startswith("NOT finished: 7/8")


def _processes_under(path: Path) -> list[int]:
    """Pids whose command line names ``path`` (the SIL's processes run from roots under it)."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if str(path) in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(proc.name))
            except OSError:
                continue
    return found


@pytest.mark.parametrize("command", ["sim", "bench"])
def test_a_sigterm_stops_every_process_and_leaves_no_temporary_directory(command: str, tmp_path: Path,
                                                                         greedy_bundle: tuple[Path, Path, Path]
                                                                         ) -> None:
    import os
    import signal
    import subprocess
    import sys

    from .conftest import REPO

    bundle, _, pub = greedy_bundle
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    argv = (["sim", "--bundle", str(bundle), "--pub", str(pub), "--json"] if command == "sim" else
            ["bench", "sim", "--bundle", str(bundle), "--pub", str(pub), "--link", "can", "--json"])
    env = {**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(scratch)}
    proc = subprocess.Popen([sys.executable, "-m", "tools", *argv], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while len(_processes_under(scratch)) < 2 and time.monotonic() < deadline:  # both runtimes are up
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.2)
        assert len(_processes_under(scratch)) >= 2 and list(scratch.glob("coophaul-sil-*"))
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in err, err
    assert list(scratch.iterdir()) == [] and _processes_under(scratch) == []
