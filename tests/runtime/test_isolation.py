"""The runtime is the leaf: it never loads torch, the trainer, the firmware simulation or the tools.

Three checks of increasing strength: importing :mod:`onboard.runtime.loop` leaves them out of
``sys.modules``; a runtime process in which importing any of them *fails* still verifies its bundle,
drives its loop and refuses a bad bundle; and, when ``COOPHAUL_ONBOARD_PYTHON`` names the
interpreter of an onboard-only install (``pip install .[onboard]`` into a fresh venv, no torch),
the runtime runs there. The SIL tests also read each runtime's own ``forbidden_modules`` report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.bundle import install_bundle
from onboard.contract.site import load_site
from onboard.runtime.stats import FORBIDDEN_PACKAGES

from .conftest import run_python

# Makes every import of a forbidden package raise, then runs the runtime's main with the given argv.
BLOCKED_MAIN = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in BLOCKED:
            raise ImportError(f'blocked in the onboard runtime: {{name}}')
        return None
sys.meta_path.insert(0, Block())
from onboard.runtime.loop import main
sys.exit(main({argv!r}))
"""


def test_importing_the_runtime_loads_none_of_the_other_packages() -> None:
    code = ("import sys, json; import onboard.runtime.loop, onboard.links.can_link, onboard.links.mavlink_link, "
            "onboard.decider.policy, onboard.bundle; print(json.dumps(sorted(m for m in sys.modules)))")
    proc = run_python(["-c", code])
    assert proc.returncode == 0, proc.stderr
    loaded = {m.split(".")[0] for m in json.loads(proc.stdout)}
    assert not loaded & set(FORBIDDEN_PACKAGES)
    assert "onnxruntime" in loaded  # and it did load what it needs


LAZY_FILTERPY = """
import json, sys
import numpy as np
import onboard.runtime.loop
held = sorted(m for m in ("scipy.stats", "scipy.ndimage") if m in sys.modules)
from filterpy.kalman import KalmanFilter
kf = KalmanFilter(dim_x=2, dim_z=1)
kf.x = np.array([[0.1], [0.0]]); kf.H = np.array([[1.0, 0.0]]); kf.R *= 0.5
kf.predict(); kf.update(np.array([[0.7]]))
import filterpy.discrete_bayes as db
print(json.dumps({"held": held, "ll": kf.log_likelihood, "stats_now": "scipy.stats" in sys.modules,
                  "normalize": db.normalize(np.array([1.0, 3.0])).tolist()}))
"""


def test_filterpy_loads_without_scipy_stats_and_stays_whole() -> None:
    """The runtime keeps scipy.stats and scipy.ndimage out (onboard.estimation.filterpy_lazy), yet filterpy's
    every function still works: the stand-ins load the real modules on first use."""
    proc = run_python(["-c", LAZY_FILTERPY])
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["held"] == []
    assert got["stats_now"]  # log_likelihood needed it, and loaded it
    assert got["normalize"] == [0.25, 0.75]
    # the same filter with filterpy imported the ordinary way gives the same log-likelihood
    plain = run_python(["-c", LAZY_FILTERPY.replace("import onboard.runtime.loop", "import filterpy")])
    assert plain.returncode == 0, plain.stderr
    assert got["ll"] == json.loads(plain.stdout)["ll"]
    assert json.loads(plain.stdout)["held"] == ["scipy.ndimage", "scipy.stats"]  # what is being avoided


@pytest.fixture(scope="module")
def root(greedy_bundle: tuple[Path, Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    bundle, _, pub = greedy_bundle
    r = tmp_path_factory.mktemp("iso") / "root"
    install_bundle(bundle, r, 0, pub, load_site("default").sha256)
    return r


def _blocked_run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return run_python(["-c", BLOCKED_MAIN.format(blocked=FORBIDDEN_PACKAGES, argv=argv)])


def test_the_runtime_runs_where_the_other_packages_cannot_be_imported(root: Path, tmp_path: Path,
                                                                      greedy_bundle: tuple[Path, Path, Path]) -> None:
    summary = tmp_path / "s.json"
    proc = _blocked_run(["--root", str(root), "--truck", "0", "--pub", str(greedy_bundle[2]), "--link", "can",
                         "--can-interface", "virtual", "--max-seconds", "1.5", "--summary", str(summary)])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["ticks"] > 20 and s["forbidden_modules"] == []
    # the refusal path too
    proc = _blocked_run(["--root", str(tmp_path / "empty"), "--truck", "0", "--pub", str(greedy_bundle[2]),
                         "--link", "can", "--can-interface", "virtual"])
    assert proc.returncode == 2 and "no bundle installed" in proc.stderr


def test_the_blocker_itself_blocks() -> None:
    """The control: the same finder does stop an import of torch (so the test above can fail)."""
    code = BLOCKED_MAIN.split("from onboard.runtime.loop")[0].format(blocked=FORBIDDEN_PACKAGES) + "import torch\n"
    proc = run_python(["-c", code])
    assert proc.returncode != 0 and "blocked in the onboard runtime: torch" in proc.stderr


@pytest.mark.skipif(not os.environ.get("COOPHAUL_ONBOARD_PYTHON"),
                    reason="set COOPHAUL_ONBOARD_PYTHON to the python of an onboard-only install to run this")
def test_the_runtime_runs_in_an_onboard_only_install(root: Path, tmp_path: Path,
                                                      greedy_bundle: tuple[Path, Path, Path]) -> None:
    from firmware_sim.sil import installed_env

    python = os.environ["COOPHAUL_ONBOARD_PYTHON"]
    env = installed_env()
    no_torch = subprocess.run([python, "-c", "import torch"], capture_output=True, text=True, env=env, cwd="/")
    assert no_torch.returncode != 0  # really an install without torch
    summary = tmp_path / "s.json"
    proc = subprocess.run([python, "-m", "onboard.runtime", "--root", str(root), "--truck", "0", "--pub",
                           str(greedy_bundle[2]), "--link", "can", "--can-interface", "virtual", "--max-seconds", "1.5",
                           "--summary", str(summary)], capture_output=True, text=True, env=env, cwd="/", timeout=60)
    assert proc.returncode == 0, proc.stderr
    ran = json.loads(summary.read_text())
    assert ran["ticks"] > 20
    where = subprocess.run([python, "-c", "import onboard; print(onboard.__file__)"],
                           capture_output=True, text=True, env=env, cwd="/").stdout.strip()
    assert Path(where).parent.parent.name == "site-packages"  # the installed copy, not this checkout's
    # the truck's install is the runtime alone: no trainer, simulator, tools (fuzzers, benches) or tests
    shipped = subprocess.run([python, "-c", "import importlib.util as u; print([m for m in ('tools', 'trainer', "
                              "'firmware_sim', 'tests') if u.find_spec(m)])"], capture_output=True, text=True, env=env,
                             cwd="/")
    assert shipped.returncode == 0 and shipped.stdout.strip() == "[]", shipped.stdout + shipped.stderr
    # and a truck installs a bundle itself, as `coophaul flash` has it do over ssh
    bundle, _, pub = greedy_bundle
    site_sha = load_site("default").sha256
    flashed = subprocess.run([python, "-m", "onboard.bundle", "install", str(bundle), "--root", str(tmp_path / "root2"),
                              "--truck", "0", "--pub", str(pub), "--site-sha256", site_sha, "--provision-pub"],
                             capture_output=True, text=True, env=env, cwd="/")
    assert flashed.returncode == 0, flashed.stderr
    assert (tmp_path / "root2" / "current").is_symlink() and (tmp_path / "root2" / "signing.pub").is_file()


def test_python_m_onboard_runtime_help_explains_itself() -> None:
    proc = run_python(["-m", "onboard.runtime", "--help"])
    assert proc.returncode == 0 and "--root" in proc.stdout and "refusing" in proc.stdout
    assert sys.executable  # the same interpreter the fixtures use


@pytest.mark.skipif(not os.environ.get("COOPHAUL_ONBOARD_PYTHON"),
                    reason="set COOPHAUL_ONBOARD_PYTHON to the python of an onboard-only install (make test does)")
def test_the_installed_runtimes_deliver_the_task_in_the_loop(greedy_bundle: tuple[Path, Path, Path]) -> None:
    """The truck's install drives the whole test task: the world and its firmware from this checkout, the two
    runtimes from that install (sim --runtime-python)."""
    from firmware_sim.sil import SilConfig, run_sil

    bundle, _, pub = greedy_bundle
    r = run_sil(SilConfig(bundle=bundle, pub=pub, runtime_python=os.environ["COOPHAUL_ONBOARD_PYTHON"],
                          timeout_s=150.0))
    assert r["finished"] and r["loads_delivered"] == r["target_loads"], r
    assert r["collisions"] == 0
    assert all(x["forbidden_modules"] == [] for x in r["runtimes"])
