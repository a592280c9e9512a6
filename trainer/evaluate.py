"""Score a run's swarms on the test task with either backend (torch actors or the exported ONNX bundle)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from onboard.errors import CoophaulError
from trainer.config import config_from_dict
from trainer.env.task import TaskConfig
from trainer.export import load_run
from trainer.maddpg import Learner
from trainer.planning.optimal import solve
from trainer.rollout import run_episodes
from trainer.train import test_swarms


def load_learner(run_dir: Path) -> tuple[dict, Learner]:
    """The run's metadata and a learner acting with its kept actors (the run directory checked by export's reader)."""
    run = load_run(run_dir)
    meta = run.meta
    cfg = config_from_dict(meta["config"], where=str(run_dir / "run.json"))
    learner = Learner(cfg, len(meta["seeds"]), meta["trucks"], meta["obs_dim"], meta["n_actions"], meta["seeds"])
    learner.actor = run.actor
    return meta, learner


def evaluate_run(run_dir: Path, backend: str = "torch", bundle: Path | None = None,
                 random_starts: int = 8) -> dict:
    meta, learner = load_learner(run_dir)
    cfg = learner.cfg
    optimum = solve(TaskConfig(site=cfg.site)).optimal_steps
    if backend == "torch":
        res = test_swarms(learner, cfg, random_starts)
        steps, rnd = res.steps, res.random_finish
    elif backend == "onnx":
        if bundle is None:
            raise CoophaulError("--bundle: the onnx backend scores an exported bundle; pass --bundle BUNDLE")
        from onboard.policy import onnx_policy

        manifest_path = bundle / "manifest.json"
        if not manifest_path.is_file():
            raise CoophaulError(f"{bundle}: not a bundle (no manifest.json)")
        swarm = json.loads(manifest_path.read_text())["swarm"]
        policy: Callable[[np.ndarray], np.ndarray] = onnx_policy(bundle, meta["trucks"])
        task = TaskConfig(site=cfg.site, fee=cfg.fee, step_cost=cfg.step_cost)
        steps = run_episodes(task, policy, batch=1)
        rnd = np.full(1, np.nan)
        if random_starts:
            rnd = np.asarray([(run_episodes(task.with_overrides(start="random"), policy, batch=random_starts,
                                            seed=12345) >= 0).mean()])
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
        "swarms": swarms,
        "finish_rate": float(np.mean([s["finished"] for s in swarms])),
        "median_test_steps": float(np.median(finished)) if finished else None,
        "median_vs_optimal": round(float(np.median(finished)) / optimum, 3) if finished and optimum else None,
    }
