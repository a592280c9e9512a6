"""kill -9 at points spread through a flash: what each kill leaves on the truck, and what the next rollback does.

``python -m tools.bench.flash_kills --kills 200 [--timed] [--json]``

Each kill starts from the same truck root (bundle A installed, then B: current B, previous A) and
installs bundle C in a forked child (rotating the fleet key too, so every file an install writes is
written), which SIGKILLs itself at the k-th line it executes in :mod:`onboard.bundle.install`; the k
are spread evenly over the lines a whole install executes (``--timed``: the child is killed from outside
at moments spread evenly over an install's wall time, so inside its system calls too). After each kill:

* **bricked**: ``current`` does not verify with the root's ``signing.pub`` for its truck and site, as
  the runtime checks it at start (the state a truck that lost power there would boot into);
* then ``rollback`` runs, and it is **dishonest** unless it either switched to the bundle before the
  one it found current (A if the kill left B current, B if it left C current; ``previous`` then names
  the one it left) or refused in one line that there is nothing to roll back to (counted as ``refused``);
* **debris**: after the rollback, any entry of the root other than the pointers, the bundles they name,
  ``truck_id``, ``signing.pub``, ``fleet.key`` and the lock file.

The bundles are synthetic (random model bytes under a real signed manifest): the install never loads
the models, so their content does not matter here. Prints a summary (``--json``: one JSON object);
exits 1 if any kill bricked the root, left debris or was followed by a dishonest rollback.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

import onboard.bundle.install as install_module
from onboard.bundle import (
    FLEET_KEY_NAME,
    PUB_NAME,
    TRUCK_NAME,
    BundleError,
    bundle_id,
    install_bundle,
    rollback,
    verify_bundle,
    write_manifest,
)
from onboard.contract.observation import LAYOUT_VERSION

SITE_SHA256 = "cd" * 32
TRUCK = 0
MODEL_BYTES = 64 * 1024
KEPT = {"bundles", "current", "previous", TRUCK_NAME, PUB_NAME, FLEET_KEY_NAME, install_module.LOCK_NAME,
        install_module.INCOMING_NAME}
_INSTALL_FILE = install_module.__file__


def make_bundle(where: Path, key: Ed25519PrivateKey, rng: random.Random) -> Path:
    """A signed two-truck bundle for :data:`SITE_SHA256` with random model bytes."""
    where.mkdir(parents=True)
    for t in range(2):
        (where / f"truck_{t}.onnx").write_bytes(rng.randbytes(MODEL_BYTES))
    write_manifest(where, {
        "created": "2000-01-01T00:00:00Z", "site": "flash-kills", "site_sha256": SITE_SHA256, "trucks": 2,
        "layout_version": LAYOUT_VERSION, "obs_dim": 5, "n_actions": 3, "action_names": ["wait", "exit_0", "exit_1"],
        "models": {"0": "truck_0.onnx", "1": "truck_1.onnx"}, "nonce": rng.randrange(1 << 30),
    }, key)
    return where


def _line_tracer(limit: int | None, counter: list[int]) -> Callable[..., Any]:
    """A ``sys.settrace`` function counting the lines run in the install module; at ``limit`` it kills the process."""

    def local(frame: FrameType, event: str, _arg: object) -> Callable[..., Any]:
        if event == "line":
            counter[0] += 1
            if limit is not None and counter[0] >= limit:
                os.kill(os.getpid(), signal.SIGKILL)
        return local

    def on_call(frame: FrameType, event: str, _arg: object) -> Callable[..., Any] | None:
        return local if frame.f_code.co_filename == _INSTALL_FILE else None

    return on_call


class Scenario:
    """Three bundles, a key, and a template root with A then B installed."""

    def __init__(self, work: Path, seed: int = 0) -> None:
        rng = random.Random(seed)
        key = Ed25519PrivateKey.generate()
        self.work = work
        self.pub = work / "signing.pub"
        self.a, self.b, self.c = (make_bundle(work / name, key, rng) for name in ("A", "B", "C"))
        self.pub.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                           serialization.PublicFormat.SubjectPublicKeyInfo))
        self.fleet_old, self.fleet_new = rng.randbytes(32), rng.randbytes(32)
        self.template = work / "template"
        for b in (self.a, self.b):
            install_bundle(b, self.template, TRUCK, self.pub, SITE_SHA256, provision_pub=True, fleet_key=self.fleet_old)
        self.ids = {name: bundle_id((b / "manifest.json").read_bytes())
                    for name, b in (("A", self.a), ("B", self.b), ("C", self.c))}

    def install_c(self, root: Path) -> None:
        install_bundle(self.c, root, TRUCK, self.pub, SITE_SHA256, provision_pub=True, fleet_key=self.fleet_new)

    def lines_of_an_install(self) -> int:
        root = self.work / "count"
        shutil.copytree(self.template, root, symlinks=True)
        counter = [0]
        sys.settrace(_line_tracer(None, counter))
        try:
            self.install_c(root)
        finally:
            sys.settrace(None)
        shutil.rmtree(root)
        return counter[0]

    def seconds_of_an_install(self) -> float:
        root = self.work / "timed"
        shutil.copytree(self.template, root, symlinks=True)
        t0 = time.perf_counter()
        self.install_c(root)
        elapsed = time.perf_counter() - t0
        shutil.rmtree(root)
        return elapsed

    def kill_after(self, root: Path, seconds: float) -> bool:
        """Install C into ``root`` in a child SIGKILLed ``seconds`` after it starts; True if it died so."""
        pid = self._install_in_child(root, None)
        time.sleep(seconds)
        os.kill(pid, signal.SIGKILL)
        return _killed(pid)

    def kill_at(self, root: Path, line: int) -> bool:
        """Install C into ``root`` in a child killed at its ``line``-th install line; True if it died so."""
        return _killed(self._install_in_child(root, line))

    def _install_in_child(self, root: Path, kill_at_line: int | None) -> int:
        """A fresh copy of the template at ``root``, and a forked child installing C into it; its pid."""
        shutil.copytree(self.template, root, symlinks=True)
        pid = os.fork()
        if pid == 0:  # the child: never returns into the parent's code
            code = 0
            try:
                if kill_at_line is not None:
                    sys.settrace(_line_tracer(kill_at_line, [0]))
                self.install_c(root)
            except BaseException:
                code = 3
            finally:
                os._exit(code)
        return pid


def _killed(pid: int) -> bool:
    _, status = os.waitpid(pid, 0)
    return os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL


def _link(root: Path, name: str) -> str | None:
    try:
        return Path(os.readlink(root / name)).name
    except OSError:
        return None


def debris(root: Path) -> list[str]:
    """What in ``root`` is neither a pointer, a bundle one names, nor one of the root's kept files."""
    named = {_link(root, "current"), _link(root, "previous")}
    out = [p.name for p in root.iterdir() if p.name not in KEPT]
    bundles = root / "bundles"
    out += [f"bundles/{p.name}" for p in bundles.iterdir() if p.name not in named] if bundles.is_dir() else []
    return sorted(out)


def bricked(root: Path) -> bool:
    try:
        verify_bundle(root / "current", root / PUB_NAME, TRUCK, SITE_SHA256)
    except BundleError:
        return True
    return False


def check_kill(s: Scenario, root: Path) -> dict[str, Any]:
    """Judge one killed install in ``root``: bricked, what the rollback did, the debris after it."""
    ids = s.ids
    row: dict[str, Any] = {"bricked": bricked(root), "debris_before_rollback": len(debris(root))}
    try:
        now = rollback(root)
    except BundleError as exc:
        text = str(exc)
        row["rollback"] = "refused"
        row["honest"] = "\n" not in text and "nothing to roll back to" in text
    else:
        left = _link(root, "previous")
        want = {ids["C"]: ids["B"], ids["B"]: ids["A"]}.get(str(left))
        row["rollback"] = "switched"
        row["honest"] = now == want and _link(root, "current") == now and not bricked(root)
    row["debris"] = debris(root)
    return row


def run(kills: int, seed: int = 0, say: Callable[[str], None] = lambda _m: None, timed: bool = False) -> dict[str, Any]:
    """``kills`` kills at lines spread evenly over an install, or, ``timed``, at moments spread evenly over
    its wall time (inside the system calls too; a kill that comes after the child finished is not one)."""
    with tempfile.TemporaryDirectory(prefix="coophaul-flash-kills-") as tmp:
        s = Scenario(Path(tmp), seed)
        total = s.lines_of_an_install()
        points = sorted({max(1, min(total, round((i + 0.5) * total / kills))) for i in range(kills)})
        points += [points[i % len(points)] for i in range(kills - len(points))]  # fewer lines than kills: repeat
        seconds = s.seconds_of_an_install()
        if timed:
            say(f"an install takes {seconds * 1000:.1f} ms; killing at {kills} moments spread over it")
        else:
            say(f"an install runs {total} lines of onboard/bundle/install.py; killing at {len(set(points))} of them")
        rows: list[dict[str, Any]] = []
        for i, line in enumerate(points):
            root = Path(tmp) / f"root-{i}"
            died = s.kill_after(root, (i + 0.5) * seconds / kills) if timed else s.kill_at(root, line)
            row = {"line": None if timed else line, "killed": died, **check_kill(s, root)}
            rows.append(row)
            shutil.rmtree(root)
            if (i + 1) % 25 == 0:
                say(f"{i + 1}/{len(points)} kills")
    bad = [r for r in rows if r["bricked"] or r["debris"] or not r["honest"] or not (r["killed"] or timed)]
    return {
        "kills": len(rows), "mode": "timed" if timed else "lines", "install_lines": total,
        "install_ms": round(seconds * 1000, 1), "distinct_points": len(rows) if timed else len(set(points)),
        "killed": sum(r["killed"] for r in rows), "bricked": sum(r["bricked"] for r in rows),
        "debris_files": sum(len(r["debris"]) for r in rows),
        "left_debris_before_sweep": sum(r["debris_before_rollback"] > 0 for r in rows),
        "dishonest_rollbacks": sum(not r["honest"] for r in rows),
        "rollbacks_switched": sum(r["rollback"] == "switched" for r in rows),
        "rollbacks_refused": sum(r["rollback"] == "refused" for r in rows),
        "failures": bad[:5],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.flash_kills", description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=200, help="installs to kill (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic bundles (default 0)")
    p.add_argument("--timed", action="store_true",
                   help="kill at moments spread over an install's wall time instead of at its lines")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.kills < 1:
        print("flash_kills: error: --kills: must be at least 1", file=sys.stderr)
        return 2
    result = run(args.kills, args.seed, say=lambda m: print(m, file=sys.stderr, flush=True), timed=args.timed)
    if args.json:
        print(json.dumps(result))
    else:
        where = (f"moments of a {result['install_ms']} ms install" if args.timed else
                 f"points of {result['install_lines']} install lines")
        print(f"{result['kills']} kills at {result['distinct_points']} {where}: {result['bricked']} bricked, "
              f"{result['debris_files']} debris files after the next rollback "
              f"({result['left_debris_before_sweep']} kills left some before it), {result['dishonest_rollbacks']} "
              f"dishonest rollbacks ({result['rollbacks_switched']} switched, {result['rollbacks_refused']} refused)")
    ok = result["bricked"] == 0 and result["debris_files"] == 0 and result["dishonest_rollbacks"] == 0
    return 0 if ok and (args.timed or result["killed"] == result["kills"]) else 1  # timed: a late one may miss


if __name__ == "__main__":
    sys.exit(main())
