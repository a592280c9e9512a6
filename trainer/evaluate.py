"""Score a run's swarms on the test task with either backend (torch actors or the exported ONNX bundle)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard.bundle import PublicKeyLike, read_manifest, verify_bundle, verify_files
from onboard.errors import CoophaulError
from trainer.config import config_from_dict
from trainer.env.task import TaskConfig
from trainer.export import load_run
from trainer.maddpg import Learner
from trainer.planning.optimal import solve
from trainer.rollout import random_start_states, run_episodes
from trainer.train import test_swarms


def load_learner(run_dir: Path) -> tuple[dict, Learner]:
    """The run's metadata and a learner acting with its kept actors (the run directory checked by export's reader)."""
    run = load_run(run_dir)
    meta = run.meta
    cfg = config_from_dict(meta["config"], where=str(run_dir / "run.json"))
    learner = Learner(cfg, len(meta["seeds"]), meta["trucks"], meta["obs_dim"], meta["n_actions"], meta["seeds"])
    learner.actor = run.actor
    return meta, learner


def check_bundle(bundle: Path, run_dir: Path, meta: dict, public_key: PublicKeyLike | None = None) -> dict[str, Any]:
    """The manifest of ``bundle`` once its files match it (and, given ``public_key``, its signature verifies)
    and it was exported from the run ``meta`` describes; otherwise a one-line refusal."""
    manifest = read_manifest(bundle)
    if public_key is None:
        verify_files(bundle, manifest)
    else:
        verify_bundle(bundle, public_key, 0, manifest["site_sha256"])
    swarm = manifest.get("swarm")
    index, seed = (swarm.get("index"), swarm.get("seed")) if isinstance(swarm, dict) else (None, None)
    seeds, digest = meta["seeds"], str(manifest.get("config_digest"))[:16]
    if digest != meta["config_digest"]:
        why = f"config digest {digest}, the run's is {meta['config_digest']}"
    elif manifest["site_sha256"] != meta["site_sha256"]:
        why = f"site sha256 {manifest['site_sha256'][:12]}, the run's is {meta['site_sha256'][:12]}"
    elif isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(seeds):
        why = f"swarm {str(index)[:8]}, the run has swarms 0..{len(seeds) - 1}"
    elif seeds[index] != seed:
        why = f"swarm {index} has seed {str(seed)[:12]}, the run's swarm {index} has seed {seeds[index]}"
    else:
        return manifest
    raise CoophaulError(f"{bundle}: exported from another run than {run_dir} (the bundle's {why})")


def evaluate_run(run_dir: Path, backend: str = "torch", bundle: Path | None = None,
                 random_starts: int = 8, public_key: PublicKeyLike | None = None,
                 progress: Callable[[str], None] | None = None) -> dict:
    say = progress or (lambda _m: None)
    say(f"loading {run_dir}")
    meta, learner = load_learner(run_dir)
    cfg = learner.cfg
    say(f"solving the exact optimum of {meta['site']}")
    optimum = solve(TaskConfig(site=cfg.site)).optimal_steps
    n = len(meta["seeds"]) if backend == "torch" else 1
    say(f"scoring {n} swarm(s) through {backend} on the test task"
        + (f" and {random_starts} random starts" if random_starts else ""))
    if backend == "torch":
        res = test_swarms(learner, cfg, random_starts)
        steps, rnd = res.steps, res.random_finish
    elif backend == "onnx":
        if bundle is None:
            raise CoophaulError("--bundle: the onnx backend scores an exported bundle; pass --bundle BUNDLE")
        from onboard.decider.policy import onnx_policy

        swarm = check_bundle(bundle, run_dir, meta, public_key)["swarm"]
        policy: Callable[[np.ndarray], np.ndarray] = onnx_policy(bundle, meta["trucks"])
        task = TaskConfig(site=cfg.site, fee=cfg.fee, step_cost=cfg.step_cost)
        steps = run_episodes(task, policy, batch=1)
        rnd = np.full(1, np.nan)
        if random_starts:
            starts = random_start_states(task, random_starts)  # the starts test_swarms gives every swarm
            rnd = np.asarray([(run_episodes(task.with_overrides(start="random"), policy, batch=random_starts,
                                            start=starts) >= 0).mean()])
        meta = {**meta, "seeds": [swarm["seed"]]}
    else:
        raise CoophaulError(f"--backend: must be torch or onnx, got {backend!r}")
    swarms = []
    for i, seed in enumerate(meta["seeds"][: len(steps)]):
        fin = bool(steps[i] >= 0)
        swarms.append({
            "seed": seed,
            "finished": fin,
            "test_steps": int(steps[i]) if fin else None,
            "test_score": 200 - int(steps[i]) if fin else None,
            "random_start_finish_rate": None if np.isnan(rnd[i]) else float(rnd[i]),
        })
    finished = [s["test_steps"] for s in swarms if s["finished"]]
    return {
        "site": meta["site"],
        "backend": backend,
        "optimal_steps": optimum,
        "random_starts": random_starts,
        "swarms": swarms,
        "finish_rate": float(np.mean([s["finished"] for s in swarms])),
        "median_test_steps": float(np.median(finished)) if finished else None,
        "median_vs_optimal": round(float(np.median(finished)) / optimum, 3) if finished and optimum else None,
    }
