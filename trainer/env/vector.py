"""The borrow-pit task, stepping B independent environments at once in numpy.

One step, for every environment of the batch (all trucks decide at once):

1. A truck in service (being loaded, or dumping) waits, whatever it chose.
2. Every other truck's action names a target cell (:mod:`onboard.contract.actions`);
   an exit the cell lacks is a wait.
3. Conflicts are resolved by one symmetric rule, repeated until nothing
   changes: a move is blocked if, after all moves not yet blocked, its target
   cell would hold more trucks than its capacity, or if it would make two
   trucks pass each other on a single-lane link (swap places). *Every* move
   that breaks a rule is blocked — no truck has priority by its id — and a
   blocked move is a wait. The environment therefore never produces a
   collision: trucks that meet face to face on a single-lane road stand there
   until one of them backs off.
4. Service: a truck in service counts down; when its count reaches zero at the
   excavator it is loaded (direct reward ``reward_load``), at the fill area it
   has dumped (``reward_dump``, one load delivered). An empty truck at the
   excavator, or a loaded one at the fill area, that is not in service starts
   its service (``load_steps`` / ``dump_steps`` steps); the excavator and the
   fill area each hold one truck, so the excavator loads one truck at a time.
5. Rewards: every truck pays ``step_cost``; a truck's direct reward is its
   own, and each *other* truck receives ``fee`` times it (study eq. 11).
6. The episode terminates once ``target_loads`` are delivered and is truncated
   at the step limit. With ``autoreset`` the finished environments restart at
   once and ``info["final_obs"]`` holds their last observations.

Scores follow study eq. 12: ``step_limit - steps`` for a finished episode
(test: 200 - TS, learning: 10000 - TL); an unfinished test episode has none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.contract.actions import n_actions
from onboard.contract.observation import encode, obs_dim
from onboard.contract.site import Site
from trainer.env.task import TaskConfig


@dataclass
class EnvState:
    """The whole mutable state of a batch; copies are cheap (a few small arrays).

    Per-truck arrays are truck-major, ``(N, B)``, so that every inner loop runs
    over the contiguous batch axis.
    """

    cell: np.ndarray  # (N, B) int32
    loaded: np.ndarray  # (N, B) bool
    timer: np.ndarray  # (N, B) int32, service steps left (0: not in service)
    delivered: np.ndarray  # (B,) int32
    t: np.ndarray  # (B,) int32, steps taken

    def copy(self) -> EnvState:
        return EnvState(*(a.copy() for a in (self.cell, self.loaded, self.timer, self.delivered, self.t)))

    def take(self, index: np.ndarray) -> EnvState:
        """The environments ``index`` of the batch, as a new state."""
        return EnvState(self.cell[:, index], self.loaded[:, index], self.timer[:, index], self.delivered[index],
                        self.t[index])

    def put(self, index: np.ndarray, other: EnvState) -> None:
        """Overwrite the environments ``index`` with ``other``'s."""
        self.cell[:, index] = other.cell
        self.loaded[:, index] = other.loaded
        self.timer[:, index] = other.timer
        self.delivered[index] = other.delivered
        self.t[index] = other.t


class VectorEnv:
    """B environments of one task, stepped together. Seeded and deterministic."""

    def __init__(
        self,
        config: TaskConfig | None = None,
        batch: int = 1,
        *,
        site: Site | None = None,
        autoreset: bool = False,
        seed: int | None = None,
    ) -> None:
        self.config = config or TaskConfig()
        self.site, self.task, self.step_limit = self.config.resolve(site)
        g = self.site.graph
        self.batch = batch
        self.n_trucks = self.site.n_trucks
        self.n_cells = g.n_cells
        self.n_actions = n_actions(self.site)
        self.obs_dim = obs_dim(self.n_cells, self.n_trucks)
        self.autoreset = autoreset
        # target[c, a]: the cell action a leads to from cell c (itself for wait or a missing exit)
        target = np.concatenate([np.arange(self.n_cells)[:, None], g.neighbors], axis=1)
        target = np.where(target < 0, np.arange(self.n_cells)[:, None], target)
        self._target = target.astype(np.int32).ravel()  # flat: [cell * A + action]
        self._capacity = g.capacity
        self._single = g.single_link.ravel()  # flat: [cell * C + cell]
        self._load = g.load_cells
        self._dump = g.dump_cells
        node = self.site.node_index
        self._start_cells = np.asarray([node[s] for s in self.site.starts], dtype=np.int32)
        self._random_cells = np.flatnonzero(~self._load & ~self._dump & (g.capacity > 1))
        self._rng = np.random.default_rng(seed)
        self.state = self._initial(np.arange(batch))

    # ------------------------------------------------------------------ state
    def _initial(self, index: np.ndarray) -> EnvState:
        """Fresh episodes for the environments ``index`` of the batch."""
        n, b = self.n_trucks, index.size
        cell = np.repeat(self._start_cells[:, None], b, axis=1)
        loaded = np.zeros((n, b), dtype=bool)
        if self.config.start != "fixed":
            pick = np.ones(b, dtype=bool) if self.config.start == "random" else index % 2 == 1
            keys = self._rng.random((b, self._random_cells.size))
            rand_cell = self._random_cells[np.argsort(keys, axis=1)[:, :n]].T.astype(np.int32)
            rand_loaded = self._rng.random((n, b)) < 0.5
            cell = np.where(pick, rand_cell, cell)
            loaded = np.where(pick, rand_loaded, loaded)
        zeros = np.zeros((n, b), dtype=np.int32)
        return EnvState(cell, loaded, zeros, np.zeros(b, dtype=np.int32), np.zeros(b, dtype=np.int32))

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.state = self._initial(np.arange(self.batch))
        return self.observe()

    def clone_state(self) -> EnvState:
        return self.state.copy()

    def restore_state(self, state: EnvState) -> None:
        if state.cell.shape != (self.n_trucks, self.batch):
            raise ValueError(f"state: shape {state.cell.shape} does not match {(self.n_trucks, self.batch)}")
        self.state = state.copy()

    def observe(self, state: EnvState | None = None) -> np.ndarray:
        """Observations ``(N, B, obs_dim)`` float32, truck-major: ``obs[i]`` is truck i's."""
        s = state or self.state
        return encode(
            s.cell, s.loaded, s.timer > 0, self.task.target_loads - s.delivered, self.task.target_loads, self.n_cells
        )

    @property
    def loads_remaining(self) -> np.ndarray:
        return self.task.target_loads - self.state.delivered

    # ------------------------------------------------------------------ dynamics
    def transition(self, s: EnvState, actions: np.ndarray) -> tuple[EnvState, np.ndarray]:
        """Pure step from ``s`` with ``actions`` ``(N, B)``: the next state and direct rewards ``(N, B)``."""
        n = self.n_trucks
        cell = s.cell
        busy = s.timer > 0
        target = self._target[cell * self.n_actions + np.where(busy, 0, actions)]
        moving = target != cell
        cap = self._capacity[target]
        single = self._single[cell * self.n_cells + target]  # the move crosses a single-lane link
        # pairs that would swap places over a single-lane link, i.e. pass each other
        passing = [
            (i, j, single[i] & (target[i] == cell[j]) & (target[j] == cell[i])) for i in range(n) for j in range(i)
        ]
        new = target
        for _ in range(n + 1):
            new = np.where(moving, target, cell)
            blocked = np.zeros_like(moving)
            for i in range(n):
                ending_here = (new == target[i]).sum(axis=0)  # trucks that would end in i's target
                blocked[i] = ending_here > cap[i]
            for i, j, pair in passing:
                both = pair & moving[i] & moving[j]
                blocked[i] |= both
                blocked[j] |= both
            blocked &= moving
            if not blocked.any():
                break
            moving &= ~blocked
        new = np.where(moving, target, cell)

        timer = s.timer - busy
        finished = busy & (timer == 0)
        at_load = self._load[new]
        at_dump = self._dump[new]
        got_load = finished & at_load
        got_dump = finished & at_dump
        loaded = (s.loaded | got_load) & ~got_dump
        idle = timer == 0
        timer = np.where(idle & at_load & ~loaded, self.task.load_steps, timer)
        timer = np.where(idle & at_dump & loaded, self.task.dump_steps, timer)
        delivered = s.delivered + got_dump.sum(axis=0, dtype=np.int32)
        direct = got_load * np.float32(self.config.reward_load) + got_dump * np.float32(self.config.reward_dump)
        return EnvState(new, loaded, timer.astype(np.int32), delivered, s.t + 1), direct.astype(np.float32)

    def shape_rewards(self, direct: np.ndarray) -> np.ndarray:
        """Study eq. 11: each other truck gets ``fee * r_direct``; everyone pays the step cost."""
        fee = np.float32(self.config.fee)
        shared = direct.sum(axis=0) - direct
        return direct + fee * shared - np.float32(self.config.step_cost)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every environment with ``actions`` ``(N, B)`` (truck-major).

        Returns ``obs (N, B, obs_dim), rewards (N, B), terminated (B,), truncated (B,), info``.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.n_trucks, self.batch):
            raise ValueError(f"actions: shape {actions.shape}, expected {(self.n_trucks, self.batch)}")
        if actions.min(initial=0) < 0 or actions.max(initial=0) >= self.n_actions:
            raise ValueError(f"actions: must be in 0..{self.n_actions - 1}")
        self.state, direct = self.transition(self.state, actions)
        rewards = self.shape_rewards(direct)
        terminated = self.state.delivered >= self.task.target_loads
        truncated = (self.state.t >= self.step_limit) & ~terminated
        info: dict[str, Any] = {"steps": self.state.t.copy(), "delivered": self.state.delivered.copy()}
        obs = self.observe()
        done = terminated | truncated
        if self.autoreset and done.any():
            info["final_obs"] = obs.copy()
            info["final_state"] = self.state.copy()
            obs[:, np.flatnonzero(done)] = self.reset_envs(np.flatnonzero(done))
        return obs, rewards, terminated, truncated, info

    def reset_envs(self, index: np.ndarray) -> np.ndarray:
        """Start fresh episodes in the environments ``index``; their observations ``(N, len(index), D)``."""
        fresh = self._initial(index)
        self.state.put(index, fresh)
        return self.observe(fresh)
