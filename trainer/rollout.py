"""Run a policy on a batch of test episodes and read off steps and scores (study eq. 12)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from trainer.env.task import TaskConfig
from trainer.env.vector import EnvState, VectorEnv

RANDOM_STARTS_SEED = 12345  # the seed of the test's random starts (validation in training, evaluate)


def random_start_states(config: TaskConfig, n: int, seed: int = RANDOM_STARTS_SEED) -> EnvState:
    """``n`` seeded random starts of ``config``'s site, none of them the test's fixed start.

    They depend on ``n`` and ``seed`` only: every swarm of a run, whatever the run's number of swarms and
    whichever backend acts, is tested on the same starts.
    """
    env = VectorEnv(config.with_overrides(start="random"), n, seed=seed)
    env.reset(seed=seed)
    fixed = VectorEnv(config.with_overrides(start="fixed"), 1).state
    for _ in range(100):
        same = ((env.state.cell == fixed.cell) & (env.state.loaded == fixed.loaded)).all(axis=0)
        if not same.any():
            break
        env.reset_envs(np.flatnonzero(same))
    return env.state


def run_episodes(
    config: TaskConfig,
    policy: Callable[[np.ndarray], np.ndarray],
    batch: int = 1,
    seed: int = 0,
    start: EnvState | None = None,
) -> np.ndarray:
    """Steps each of ``batch`` episodes took to finish, ``-1`` where it hit the step limit.

    ``policy`` maps observations ``(N, B, obs_dim)`` to actions ``(N, B)``. ``start``: the episodes' first
    state (``batch`` environments), instead of ``config``'s starts drawn with ``seed``.
    """
    env = VectorEnv(config, batch, seed=seed)
    obs = env.reset(seed=seed)
    if start is not None:
        env.restore_state(start)
        obs = env.observe()
    steps = np.full(batch, -1, dtype=np.int64)
    live = np.ones(batch, dtype=bool)
    while live.any():
        obs, _, term, trunc, info = env.step(policy(obs))
        steps[live & term] = info["steps"][live & term]
        live &= ~(term | trunc)
    return steps


def episode_score(steps: int | None, limit: int = 200) -> int | None:
    """Study eq. 12: ``limit - TS`` (or ``10000 - TL``) for a finished episode; ``None`` if it did not finish."""
    return None if steps is None or steps < 0 else int(limit - steps)


def scores(steps: np.ndarray, limit: int) -> list[int | None]:
    """:func:`episode_score` of each episode (``-1`` marks an unfinished one)."""
    return [episode_score(int(s), limit) for s in np.asarray(steps)]
