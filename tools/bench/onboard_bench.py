"""The onboard runtime's budgets, measured: tick and decision latency, loop jitter, memory; the decoders under fuzz.

* **Tick and decision latency** — :mod:`tools.bench.decision_latency`, in a fresh interpreter holding only
  the onboard runtime, on the real code paths: the tick (the inputs of a control period fed in, then the command
  computed: pose and peer filters, map-matching, the behaviour table, pure pursuit, the safety check; the
  decision excluded) and the decision the loop takes after the send (task belief, the observation built in
  place, the ONNX actor on one thread, the standstill breaker, the capacity hold). The actor is exported by the
  real export tool from a randomly initialised actor of the default training width, so the model is the size
  a trained one has. Timed with ``perf_counter``, back to back and paced one control period apart (``paced``),
  and counted in bytecodes (``bytecodes``), which do not move with the machine's load. The runtimes of the
  jitter SIL report their own tick and decision times in the loop too (``in_loop_tick_us``,
  ``in_loop_decide_us``). With ``--onboard-python`` (by default this checkout's ``.venv-onboard`` where it is
  built) it is all timed in a truck's install.
* **Loop jitter and memory** — from real runtime processes: a SIL (world + one runtime process
  per truck) left running for ``jitter_seconds`` after start-up; each runtime records how late
  every 50 Hz tick woke against its monotonic schedule, and its resident set size.
* **Fuzz** (``--fuzz``) — :func:`tools.fuzz.links.run_fuzz` over both decoders and
  :func:`tools.fuzz.bundles.fuzz_bundle_loader`.

The machine's load is reported with the figures, and beside each timed stretch the share of the CPUs the
hypervisor took meanwhile, ``host_steal_percent`` (:mod:`tools.bench.host_steal`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from onboard.contract.actions import n_actions
from onboard.contract.observation import site_obs_dim
from onboard.contract.site import load_site
from onboard.errors import CoophaulError
from tools.bench.host_steal import StealMeter

REPO = Path(__file__).resolve().parents[2]

Progress = Callable[[str], None]


def random_bundle(work: Path, site_name: str = "default", hidden: int = 64, seed: int = 0) -> tuple[Path, Path]:
    """Export a bundle from a randomly initialised actor with the real export tool; returns (bundle, signing.pub)."""
    import torch

    from tools.commands.keys import load_signing_key, new_keypair
    from trainer.export import write_bundle
    from trainer.nets import BatchedMLP

    site = load_site(site_name)
    run = work / "run"
    run.mkdir(parents=True)
    n, d, a = site.n_trucks, site_obs_dim(site), n_actions(site)
    gens = [torch.Generator().manual_seed(seed * 100 + i) for i in range(n)]
    net = BatchedMLP(n, [d, hidden, hidden, a], generators=gens)
    meta = {"config": {"site": site_name, "hidden": hidden}, "seeds": [seed], "site": site.name,
            "site_sha256": site.sha256, "config_digest": "bench-random", "code_version": "bench", "trucks": n,
            "obs_dim": d, "n_actions": a}
    (run / "run.json").write_text(json.dumps(meta))
    torch.save({"actor": net.state_dict(), "header": {"seeds": [seed]}}, run / "actors.pt")
    priv, pub, _ = new_keypair(work / "keys")
    write_bundle(run, work / "bundle", load_signing_key(priv), swarm=0)
    return work / "bundle", pub


def decision_latency(site: str, model: Path, decisions: int = 10_000, seed: int = 0,
                     paced: int = 0, bytecodes: int = 300, python: str | None = None) -> dict[str, Any]:
    """Time ``decisions`` ticks and decisions back to back (and ``paced`` more, one control period apart) in a
    fresh interpreter that loads only the onboard runtime (:mod:`tools.bench.decision_latency`); returns its JSON.
    That is this checkout's code, or, with ``python``, the code of that interpreter's own install (a truck's)."""
    args = ["--model", str(model), "--site", site, "--decisions", str(decisions), "--seed", str(seed), "--paced",
            str(paced), "--bytecodes", str(bytecodes)]
    cmd = [sys.executable, "-m", "tools.bench.decision_latency", *args]
    env, cwd = None, REPO
    if python is not None:
        # A truck's install holds onboard/ alone: the script runs by its path (it imports only onboard), outside the
        # checkout, which would otherwise come first on the path.
        from firmware_sim.sil import installed_env

        cmd = [python, str(Path(__file__).with_name("decision_latency.py")), *args]
        env, cwd = installed_env(), model.parent
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, check=False)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise CoophaulError(f"decision-latency process failed (exit {done.returncode}): {last}")
    return json.loads(done.stdout)


def loop_jitter(bundle: Path, pub: Path, seconds: float, link: str, progress: Progress,
                runtime_python: str | None = None, rt_priority: int | None = None) -> dict[str, Any]:
    """Run a SIL for ``seconds`` after start-up and read the runtimes' own jitter and memory figures; with
    ``rt_priority``, their loops at that SCHED_FIFO priority (``--rt-priority``; None: the runtime's default)."""
    from firmware_sim.sil import Sil, SilConfig

    config = SilConfig(bundle=bundle, link=link, pub=pub, timeout_s=seconds + 60.0,
                       stop_when_finished=False, runtime_python=runtime_python,
                       runtime_args=() if rt_priority is None else ("--rt-priority", str(rt_priority)))
    with Sil(config, progress) as sil:
        sil.wait_until(sil.operating, 60.0, "starting")
        t0 = time.monotonic()
        with StealMeter() as steal:
            sil.wait_until(lambda: False, seconds, f"measuring loop jitter for {seconds:g} s")
        measured = time.monotonic() - t0
        sil.stop()
        result = sil.result()
    rts = result["runtimes"]
    return {
        "link": link,
        "measured_s": round(measured, 1),
        "per_truck": [{"truck": r["truck"], "jitter_ms": r["jitter_ms"], "in_loop_tick_us": r.get("tick_us"),
                       "in_loop_tick_parts_us": r.get("tick_parts_us"),
                       "in_loop_broadcast_us": r.get("broadcast_us"),
                       "rss_mb": r["rss_mb"],
                       "peak_rss_mb": r["peak_rss_mb"], "rss_parts_mb": r.get("rss_parts_mb"),
                       "in_loop_decide_us": r["decision_us"],
                       "loop_policy": r.get("loop_policy")} for r in rts],
        "p99_ms": max((r["jitter_ms"] or {}).get("p99", math.nan) for r in rts),
        "rss_mb": max(r["peak_rss_mb"] or math.nan for r in rts),
        "task_finished_meanwhile": result["finished"],
        "host_steal_percent": steal.percent,
    }


def fuzz(cases: int = 100_000, bundle_cases: int = 10_000, seed: int = 0) -> dict[str, Any]:
    from tools.fuzz.bundles import fuzz_bundle_loader
    from tools.fuzz.links import run_fuzz

    return {"links": run_fuzz(cases, seed), "bundle_loader": fuzz_bundle_loader(bundle_cases, seed)}


def run(site: str = "default", decisions: int = 10_000, jitter_seconds: float = 30.0, link: str = "mavlink",
        with_fuzz: bool = False, progress: Progress | None = None, paced: int = 300,
        onboard_python: str | None = None, rt_priority: int | None = None) -> dict[str, Any]:
    """The onboard suite. With ``onboard_python`` (a truck's install) the latency and the jitter SIL's
    runtimes run there."""
    say = progress or (lambda _m: None)
    load_site(site)  # a bad site name fails here, in one line, before any work
    if onboard_python is not None:
        from firmware_sim.sil import installed_python

        onboard_python = installed_python(onboard_python, "--onboard-python")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="coophaul-bench-") as tmp:
        say("exporting a random-weight actor")
        bundle, pub = random_bundle(Path(tmp), site)
        say(f"timing {decisions} ticks and decisions back to back, then {paced} one control period apart")
        with StealMeter() as steal:
            latency = decision_latency(site, bundle / "truck_0.onnx", decisions, paced=paced, python=onboard_python)
        latency["host_steal_percent"] = steal.percent
        jitter = loop_jitter(bundle, pub, jitter_seconds, link, say, runtime_python=onboard_python,
                             rt_priority=rt_priority)
    result: dict[str, Any] = {
        "tick_us": latency["tick_us"],
        "decision_us": latency["decision_us"],
        "latency": latency,
        "jitter_ms": {"p99": jitter["p99_ms"], "link": link, "measured_s": jitter["measured_s"],
                      "host_steal_percent": jitter["host_steal_percent"], "per_truck": jitter["per_truck"]},
        "rss_mb": jitter["rss_mb"],
        "targets": {"tick_p99_us": 1000, "decision_p99_us": 5000, "jitter_p99_ms": 1.0, "rss_mb": 150},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
    }
    if with_fuzz:
        say("fuzzing the link decoders (100,000 cases) and the bundle loader (10,000)")
        result["fuzz"] = fuzz()
    return result


def run_sim(bundle: Path | None = None, pub: Path | None = None, links: tuple[str, ...] = ("can", "mavlink"),
            speedup: float = 6.0, timeout_s: float = 180.0, site: str = "default",
            progress: Progress | None = None) -> dict[str, Any]:
    """One SIL test task per link: wall time, decision steps, vetoes, separation. Without ``bundle`` a
    random-weight actor drives (it will not finish the task: that run measures the SIL's costs only)."""
    from firmware_sim.sil import SilConfig, run_sil

    say = progress or (lambda _m: None)
    out: dict[str, Any] = {"speedup": speedup, "loadavg_before": [round(x, 2) for x in os.getloadavg()]}
    with tempfile.TemporaryDirectory(prefix="coophaul-bench-") as tmp:
        if bundle is None:
            say("no --bundle: exporting a random-weight actor (it is not expected to finish the task)")
            bundle, pub = random_bundle(Path(tmp), site)
            timeout_s = min(timeout_s, 40.0)
        for link in links:
            r = run_sil(SilConfig(bundle=bundle, site=site, link=link, pub=pub, timeout_s=timeout_s,
                                  speedup=speedup), lambda m, link=link: say(f"{link}: {m}"))
            out[link] = {k: r[k] for k in ("finished", "decision_steps", "wall_s", "episode_s", "step_s",
                                           "loads_delivered", "vetoes", "collisions", "min_distance_m")}
            out[link]["jitter_p99_ms"] = [(x["jitter_ms"] or {}).get("p99") for x in r["runtimes"]]
            out[link]["rss_mb"] = [x["rss_mb"] for x in r["runtimes"]]
    out["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    return out
