"""A PettingZoo ParallelEnv over one environment of :class:`VectorEnv`."""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from onboard.contract.actions import action_names
from trainer.env.task import TaskConfig
from trainer.env.vector import EnvState, VectorEnv


class BorrowPitParallelEnv(ParallelEnv):
    """The borrow-pit task as a PettingZoo parallel environment (agents ``truck_<id>``)."""

    metadata: ClassVar[dict[str, Any]] = {"name": "coophaul_borrow_pit_v1", "render_modes": ["ansi"]}

    def __init__(self, config: TaskConfig | None = None, render_mode: str | None = None) -> None:
        self._env = VectorEnv(config or TaskConfig(), batch=1)
        self.site = self._env.site
        self.possible_agents = [f"truck_{i}" for i in range(self._env.n_trucks)]
        self.agents: list[str] = []
        self.render_mode = render_mode
        self.action_names = action_names(self.site)

    @functools.cache  # noqa: B019 - PettingZoo asks for the same space object each call
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, shape=(self._env.obs_dim,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(self._env.n_actions)

    def _obs(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[i, 0] for i, a in enumerate(self.possible_agents)}

    def _info(self) -> dict[str, dict[str, Any]]:
        s = self._env.state
        return {
            a: {"steps": int(s.t[0]), "delivered": int(s.delivered[0]), "cell": int(s.cell[i, 0])}
            for i, a in enumerate(self.possible_agents)
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs = self._env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._obs(obs), self._info()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset()")
        a = np.asarray([[int(actions.get(agent, 0))] for agent in self.possible_agents])
        obs, rew, term, trunc, _ = self._env.step(a)
        info = self._info()
        agents = self.agents
        terminated = {ag: bool(term[0]) for ag in agents}
        truncated = {ag: bool(trunc[0]) for ag in agents}
        result = (
            {ag: obs[i, 0] for i, ag in enumerate(self.possible_agents) if ag in agents},
            {ag: float(rew[i, 0]) for i, ag in enumerate(self.possible_agents) if ag in agents},
            terminated,
            truncated,
            {ag: info[ag] for ag in agents},
        )
        if term[0] or trunc[0]:
            self.agents = []
        return result

    def clone_state(self) -> EnvState:
        return self._env.clone_state()

    def restore_state(self, state: EnvState) -> None:
        self._env.restore_state(state)

    def render(self) -> str:
        s = self._env.state
        g = self.site.graph
        parts = [
            f"{a}@{g.cell_name(self.site, int(s.cell[i, 0]))}{'*' if s.loaded[i, 0] else ''}"
            for i, a in enumerate(self.possible_agents)
        ]
        return f"t={int(s.t[0])} delivered={int(s.delivered[0])} " + " ".join(parts)

    def close(self) -> None:
        pass


def parallel_env(site: str = "default", render_mode: str | None = None, **task_overrides: Any) -> BorrowPitParallelEnv:
    """``parallel_env(site="default", fee=0.6, mode="learn")``: the task as a PettingZoo ParallelEnv."""
    config = TaskConfig(site=site).with_overrides(**task_overrides)
    return BorrowPitParallelEnv(config, render_mode=render_mode)
