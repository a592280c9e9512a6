"""The onboard runtime's budgets, measured: decision latency, loop jitter, memory; the decoders under fuzz.

* **Decision latency** — :mod:`tools.bench.decision_latency`, in a fresh interpreter holding only
  the onboard runtime, on the real code path: a position fix into the pose filter, then one
  :meth:`TruckRuntime.tick` that takes a decision (map-matching, peers, the observation built in
  place, the ONNX actor on one thread, the capacity hold, pure pursuit, the safety check). The
  actor is exported by the real export tool from a randomly initialised actor of the default
  training width, so the model is the size a trained one has. Timed with ``perf_counter``.
  The same decisions are also timed *paced* (``paced``): one after every few control periods of
  sleeping and steering, as the runtime's loop takes them. On this shared virtual machine a
  decision after idle costs several times a back-to-back one (the caches that held onnxruntime's
  path are gone: a 20 ms busy spin leaves it as cold as a 20 ms sleep); the reference loop timed
  after the same idle shows the machine's share. The runtimes of the jitter SIL report their own
  ``decide`` time in the loop too (``in_loop_decide_us``: the policy step only, without the fix), and where
  it went (``in_loop_split_us``: on the CPU, or off it — preempted, blocked, host; the decisions over 200 µs
  counted by the cause that kept them longest, :class:`onboard.runtime_stats.DecisionSplit`).
  And the bytecodes the interpreter executes per decision (``bytecodes``, with the functions that
  execute most): unlike the microseconds it does not move with the machine's load, so two commits'
  decision paths compare on it even on this host.
  With ``--onboard-python`` (by default this checkout's ``.venv-onboard`` where it is built) the decision is
  timed in a truck's install, its decision path compiled by mypyc (``setup.py``), and in this checkout's
  interpreted code, in alternating rounds (:func:`compared_latency`); ``decision_us`` is then the truck's.
* **Loop jitter and memory** — from real runtime processes: a SIL (world + one runtime process
  per truck) left running for ``jitter_seconds`` after start-up; each runtime records how late
  every 50 Hz tick woke against its monotonic schedule, and its resident set size.
* **Fuzz** (``--fuzz``) — :func:`onboard.links.fuzz.run_fuzz` over both decoders and
  :func:`onboard.bundle.fuzz_bundle_loader`.

The machine's load is reported with the figures: this is a shared 2-core machine; and beside each timed
stretch (each round of decisions, the jitter SIL) the share of the CPUs the hypervisor took meanwhile,
``host_steal_percent`` (:mod:`tools.bench.host_steal`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from onboard.actions import n_actions
from onboard.errors import CoophaulError
from onboard.observation import site_obs_dim
from onboard.site import load_site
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
    """Time ``decisions`` decisions back to back (and ``paced`` more, paced like the runtime's loop) in a
    fresh interpreter that loads only the onboard runtime (:mod:`tools.bench.decision_latency`); returns its JSON.
    That is this checkout's code, or, with ``python``, the code of that interpreter's own install (a truck's)."""
    cmd = [python or sys.executable, "-m", "tools.bench.decision_latency", "--model", str(model), "--site", site,
           "--decisions", str(decisions), "--seed", str(seed), "--paced", str(paced), "--bytecodes", str(bytecodes)]
    env, cwd = None, REPO
    if python is not None:  # outside the checkout, which `python -m` would put first on the path
        from firmware_sim.sil import installed_env

        env, cwd = installed_env(), model.parent
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, check=False)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise CoophaulError(f"decision-latency process failed (exit {done.returncode}): {last}")
    return json.loads(done.stdout)


def compared_latency(site: str, model: Path, decisions: int, paced: int, onboard_python: str, rounds: int,
                     say: Progress) -> dict[str, Any]:
    """The decision timed in a truck's install (``onboard_python``: its decision path compiled) and, as the
    same-run baseline, in this checkout (interpreted), alternating for ``rounds`` rounds, so a phase of the
    shared machine falls on both; paced decisions and bytecodes in the first round only. Per side: each
    round's figures and their medians; and compiled over interpreted: of the medians, and of each side's median
    decision over its runs' own reference (the same-run baseline of :mod:`tools.bench.decision_latency`)."""
    sides: dict[str, list[dict[str, Any]]] = {"installed": [], "interpreted": []}
    for r in range(rounds):
        for side, python in (("interpreted", None), ("installed", onboard_python)):
            say(f"round {r + 1}/{rounds}: timing {decisions} decisions, {side} "
                f"({'this checkout' if python is None else python})")
            with StealMeter() as steal:
                timed = decision_latency(site, model, decisions, paced=paced if r == 0 else 0,
                                         bytecodes=300 if r == 0 else 0, python=python)
            sides[side].append(timed | {"host_steal_percent": steal.percent})
    out: dict[str, Any] = {}
    for side, runs in sides.items():
        first = dict(runs[0])
        first.update({k: round(statistics.median(x[k] for x in runs), 1) for k in ("p50", "p99", "p99.9")})
        first["max"] = max(x["max"] for x in runs)
        steals = [x["host_steal_percent"] for x in runs]  # the side's figure is its rounds', like p50 and p99
        first["host_steal_percent"] = None if None in steals else round(statistics.median(steals), 1)
        first["rounds"] = [{k: x[k] for k in ("p50", "p99", "p99.9", "max", "host_steal_percent")}
                           | {"reference": x["reference"]} for x in runs]
        out[side] = first
    ratio: dict[str, Any] = {q: round(out["installed"][q] / out["interpreted"][q], 2) for q in ("p50", "p99")}

    def per_reference(runs: list[dict[str, Any]], q: str) -> float:  # the decision in units of its run's reference
        return statistics.median(x[q] / x["reference"][q] for x in runs)

    # the machine's phases last minutes and need not fall alike on both sides: each run's figure over its own
    # reference loop's takes the phase out
    for q in ("p50", "p99"):
        ratio[f"{q}_per_reference"] = round(per_reference(sides["installed"], q) /
                                            per_reference(sides["interpreted"], q), 2)
    out["installed_over_interpreted"] = ratio
    return out


def loop_jitter(bundle: Path, pub: Path, seconds: float, link: str, progress: Progress,
                runtime_python: str | None = None, rt_priority: int = 0) -> dict[str, Any]:
    """Run a SIL for ``seconds`` after start-up and read the runtimes' own jitter and memory figures; with
    ``rt_priority``, their loops at SCHED_FIFO (``--rt-priority``)."""
    from firmware_sim.sil import Sil, SilConfig

    config = SilConfig(bundle=bundle, link=link, pub=pub, timeout_s=seconds + 60.0,
                       stop_when_finished=False, runtime_python=runtime_python,
                       runtime_args=("--rt-priority", str(rt_priority)) if rt_priority else ())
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
        "per_truck": [{"truck": r["truck"], "decision_path": r.get("decision_path"), "jitter_ms": r["jitter_ms"],
                       "rss_mb": r["rss_mb"],
                       "peak_rss_mb": r["peak_rss_mb"], "rss_parts_mb": r.get("rss_parts_mb"),
                       "in_loop_decide_us": r["decision_us"], "in_loop_split_us": r.get("decision_split_us"),
                       "rehearsals": r.get("rehearsals"),
                       "foresight": r.get("foresight"), "loop_policy": r.get("loop_policy")} for r in rts],
        "p99_ms": max((r["jitter_ms"] or {}).get("p99", math.nan) for r in rts),
        "rss_mb": max(r["peak_rss_mb"] or math.nan for r in rts),
        "task_finished_meanwhile": result["finished"],
        "host_steal_percent": steal.percent,
    }


def fuzz(cases: int = 100_000, bundle_cases: int = 10_000, seed: int = 0) -> dict[str, Any]:
    from onboard.bundle import fuzz_bundle_loader
    from onboard.links.fuzz import run_fuzz

    return {"links": run_fuzz(cases, seed), "bundle_loader": fuzz_bundle_loader(bundle_cases, seed)}


def run(site: str = "default", decisions: int = 10_000, jitter_seconds: float = 30.0, link: str = "mavlink",
        with_fuzz: bool = False, progress: Progress | None = None, paced: int = 300,
        onboard_python: str | None = None, rounds: int = 4, rt_priority: int = 0) -> dict[str, Any]:
    """The onboard suite. With ``onboard_python`` (a truck's install) the decision is timed there and here in
    alternating rounds (:func:`compared_latency`): ``decision_us`` is the truck's, ``decision_us_interpreted``
    this checkout's; and the jitter SIL runs the truck runtimes there."""
    say = progress or (lambda _m: None)
    load_site(site)  # a bad site name fails here, in one line, before any work
    if onboard_python is not None:
        from firmware_sim.sil import installed_python

        onboard_python = installed_python(onboard_python, "--onboard-python")
    load_before = os.getloadavg()
    compared: dict[str, Any] | None = None
    with tempfile.TemporaryDirectory(prefix="coophaul-bench-") as tmp:
        say("exporting a random-weight actor")
        bundle, pub = random_bundle(Path(tmp), site)
        if onboard_python is None:
            say(f"timing {decisions} decisions back to back, then {paced} paced like the runtime's loop")
            with StealMeter() as steal:
                latency = decision_latency(site, bundle / "truck_0.onnx", decisions, paced=paced)
            latency["host_steal_percent"] = steal.percent
        else:
            compared = compared_latency(site, bundle / "truck_0.onnx", decisions, paced, onboard_python, rounds, say)
            latency = compared["installed"]
        jitter = loop_jitter(bundle, pub, jitter_seconds, link, say, runtime_python=onboard_python,
                             rt_priority=rt_priority)
    result: dict[str, Any] = {
        "decision_us": latency,
        "jitter_ms": {"p99": jitter["p99_ms"], "link": link, "measured_s": jitter["measured_s"],
                      "host_steal_percent": jitter["host_steal_percent"], "per_truck": jitter["per_truck"]},
        "rss_mb": jitter["rss_mb"],
        "targets": {"decision_p99_us": 200, "jitter_p99_ms": 2.0, "rss_mb": 150},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
    }
    if compared is not None:
        result["decision_us_interpreted"] = compared["interpreted"]
        result["installed_over_interpreted"] = compared["installed_over_interpreted"]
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
