"""Run a policy on a batch of test episodes and read off steps and scores (study eq. 12)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv


def run_episodes(
    config: TaskConfig,
    policy: Callable[[np.ndarray], np.ndarray],
    batch: int = 1,
    seed: int = 0,
) -> np.ndarray:
    """Steps each of ``batch`` episodes took to finish, ``-1`` where it hit the step limit.

    ``policy`` maps observations ``(N, B, obs_dim)`` to actions ``(N, B)``.
    """
    env = VectorEnv(config, batch, seed=seed)
    obs = env.reset(seed=seed)
    steps = np.full(batch, -1, dtype=np.int64)
    live = np.ones(batch, dtype=bool)
    while live.any():
        obs, _, term, trunc, info = env.step(policy(obs))
        steps[live & term] = info["steps"][live & term]
        live &= ~(term | trunc)
    return steps


def scores(steps: np.ndarray, limit: int) -> list[int | None]:
    """Study eq. 12 per episode: ``limit - steps`` if it finished, else ``None``."""
    return [None if s < 0 else int(limit - s) for s in np.asarray(steps)]
