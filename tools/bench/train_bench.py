"""Training cost: one swarm to the default budget, and what batching 64 swarms saves, in one run."""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from trainer.config import load_config
from trainer.train import SwarmTrainer


def _iteration_seconds(swarms: int, config: str, iterations: int) -> float:
    """Seconds per training iteration (collect + one update) once learning has started."""
    cfg = load_config(config, eval_every=10**9, checkpoint_every=10**9, learning_starts=0)
    with tempfile.TemporaryDirectory() as tmp:
        tr = SwarmTrainer(cfg, list(range(swarms)), Path(tmp), quiet=True)
        for _ in range(max(cfg.n_step + 1, cfg.batch_size // cfg.envs_per_swarm + 1)):
            tr._collect()
        start = time.perf_counter()
        for _ in range(iterations):
            tr._collect()
            tr._learn()
        return (time.perf_counter() - start) / iterations


def run(config: str = "maximum-fee0", iterations: int = 100, full: bool = True) -> dict:
    torch.set_num_threads(load_config(config).threads)
    one = _iteration_seconds(1, config, iterations)
    many = _iteration_seconds(64, config, max(10, iterations // 4))
    out: dict = {
        "bench": "train",
        "config": config,
        "seconds_per_iteration": {"1": round(one, 5), "64": round(many, 5)},
        "cost_64_vs_1": round(many / one, 2),  # 64 swarms cost this many times one swarm
        "machine": platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    if full:
        cfg = load_config(config)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            res = SwarmTrainer(cfg, [0], Path(tmp), quiet=True).run()
            out["one_swarm"] = {
                "seconds": round(time.perf_counter() - start, 1),
                "env_steps": cfg.env_steps,
                "finished": res["swarms"][0]["finished"],
                "test_steps": res["swarms"][0]["test_steps"],
            }
    out["numpy"] = np.__version__
    return out
