"""Agent-steps per second of the vectorized environment against the PettingZoo loop, in one run."""

from __future__ import annotations

import platform
import time

import numpy as np

from trainer.env.pettingzoo_env import BorrowPitParallelEnv
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv

BATCHES = (1, 64, 1024, 4096)


def _vector_rate(config: TaskConfig, batch: int, seconds: float, seed: int) -> float:
    env = VectorEnv(config, batch, autoreset=True, seed=seed)
    rng = np.random.default_rng(seed)
    pool = rng.integers(0, env.n_actions, size=(64, env.n_trucks, batch))  # actions drawn outside the timing
    env.step(pool[0])
    steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for k in range(16):
            env.step(pool[(steps + k) % 64])
        steps += 16
    return steps * batch * env.n_trucks / elapsed


def _pettingzoo_rate(config: TaskConfig, seconds: float, seed: int) -> float:
    env = BorrowPitParallelEnv(config)
    rng = np.random.default_rng(seed)
    n_actions = env.action_space(env.possible_agents[0]).n
    env.reset(seed=seed)
    agent_steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        if not env.agents:
            env.reset()
        acts = {a: int(x) for a, x in zip(env.agents, rng.integers(0, n_actions, len(env.agents)), strict=True)}
        env.step(acts)
        agent_steps += len(acts)
    return agent_steps / elapsed


def run(site: str = "default", seconds: float = 2.0, seed: int = 0) -> dict:
    config = TaskConfig(site=site, mode="learn")
    rates = {str(b): round(_vector_rate(config, b, seconds, seed)) for b in BATCHES}
    pz = round(_pettingzoo_rate(config, seconds, seed))
    return {
        "bench": "env",
        "site": site,
        "agent_steps_per_s": rates,
        "pettingzoo_agent_steps_per_s": pz,
        "speedup_4096": round(rates["4096"] / pz, 1),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "seconds_per_point": seconds,
    }
