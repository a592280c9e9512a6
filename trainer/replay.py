"""Replay memory of every swarm, time-major, holding compact states, not observations.

All swarms step their environments in lock-step, so one ring of ``T`` time
steps by ``B = swarms x envs_per_swarm`` environments holds them all; swarm
``s`` samples only its own columns, with its own generator. A step stores each truck's cell, load and
service flag (and the loads delivered) before and after the step — a few bytes
— and observations are rebuilt on sampling by the same
:func:`onboard.contract.observation.encode` the trucks run onboard.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.contract.observation import encode
from trainer.env.vector import EnvState


@dataclass
class Batch:
    """Sampled transitions for every (swarm, truck) network, all ``(S*N, M, ...)``."""

    obs: np.ndarray  # (K, M, D) float32: truck's own observation at t
    action: np.ndarray  # (K, M) int64: its own action
    partner_actions: np.ndarray  # (K, M, N-1) int64: partners' actions at t, observer order
    all_actions: np.ndarray  # (K, M, N) int64: every truck's action in id order (central critic)
    all_obs: np.ndarray  # (K, M, N*D): every truck's observation (central critic only)
    ret: np.ndarray  # (K, M) float32: n-step discounted return of the truck's own reward
    next_obs: np.ndarray  # (K, M, D) float32: observation where the return bootstraps
    next_all_obs: np.ndarray  # (K, M, N*D)
    discount: np.ndarray  # (K, M) float32: gamma^k, 0 if the episode terminated inside the window


class Replay:
    def __init__(self, swarms: int, envs: int, n_trucks: int, capacity_steps: int, n_cells: int, target: int) -> None:
        self.s, self.e, self.n = swarms, envs, n_trucks
        self.t_cap = capacity_steps
        b = swarms * envs
        self.n_cells, self.target = n_cells, target
        shape = (capacity_steps, n_trucks, b)
        self.cell = np.zeros(shape, dtype=np.int16)
        self.loaded = np.zeros(shape, dtype=bool)
        self.busy = np.zeros(shape, dtype=bool)
        self.delivered = np.zeros((capacity_steps, b), dtype=np.int16)
        self.next_cell = np.zeros(shape, dtype=np.int16)
        self.next_loaded = np.zeros(shape, dtype=bool)
        self.next_busy = np.zeros(shape, dtype=bool)
        self.next_delivered = np.zeros((capacity_steps, b), dtype=np.int16)
        self.action = np.zeros(shape, dtype=np.int8)
        self.reward = np.zeros(shape, dtype=np.float32)
        self.term = np.zeros((capacity_steps, b), dtype=bool)
        self.trunc = np.zeros((capacity_steps, b), dtype=bool)
        self.steps = 0  # time steps written so far

    def add(self, before: EnvState, action: np.ndarray, reward: np.ndarray, term: np.ndarray, trunc: np.ndarray,
            after: EnvState) -> None:
        """One vectorised step; ``after`` is the state reached (before any autoreset)."""
        t = self.steps % self.t_cap
        self.cell[t], self.loaded[t], self.busy[t] = before.cell, before.loaded, before.timer > 0
        self.delivered[t] = before.delivered
        self.next_cell[t], self.next_loaded[t], self.next_busy[t] = after.cell, after.loaded, after.timer > 0
        self.next_delivered[t] = after.delivered
        self.action[t], self.reward[t] = action, reward
        self.term[t], self.trunc[t] = term, trunc
        self.steps += 1

    def __len__(self) -> int:
        return min(self.steps, self.t_cap) * self.e

    def _obs(self, cell: np.ndarray, loaded: np.ndarray, busy: np.ndarray, delivered: np.ndarray) -> np.ndarray:
        # (N, S*M) state -> (S*N, M, D): network k = s*N + i gets truck i's observation
        obs = encode(cell, loaded, busy, self.target - delivered, self.target, self.n_cells)
        n, sm, d = obs.shape
        return obs.reshape(n, self.s, sm // self.s, d).transpose(1, 0, 2, 3).reshape(self.s * n, sm // self.s, d)

    def sample(self, m: int, gamma: float, n_step: int, rngs: list[np.random.Generator]) -> Batch:
        """``m`` transitions per network; swarm ``s`` draws its own from ``rngs[s]`` alone."""
        s, n = self.s, self.n
        if len(rngs) != s:
            raise ValueError(f"replay: {len(rngs)} generators for {s} swarms")
        filled = min(self.steps, self.t_cap)
        oldest = self.steps - filled
        span = filled - n_step + 1  # windows that fit in what is stored
        if span < 1:
            raise ValueError("replay: not enough steps stored to sample")
        draws = np.stack([g.integers(0, span * self.e, size=m) for g in rngs])  # (S, M): a (time, env) pair each
        t0 = (oldest + draws // self.e).ravel()
        col = (np.arange(s)[:, None] * self.e + draws % self.e).ravel()
        # n-step return of each truck's own reward; stop at the first episode end (eq. 6 target)
        ret = np.zeros((n, s * m), dtype=np.float32)
        alive = np.ones(s * m, dtype=bool)
        boot_t = t0 % self.t_cap
        discount = np.zeros(s * m, dtype=np.float32)
        for k in range(n_step):
            tk = (t0 + k) % self.t_cap
            ret += np.where(alive, gamma**k * self.reward[tk, :, col].T, 0.0)
            boot_t = np.where(alive, tk, boot_t)
            discount = np.where(alive, gamma ** (k + 1) * ~self.term[tk, col], discount)
            alive &= ~(self.term[tk, col] | self.trunc[tk, col])
        t_now = t0 % self.t_cap
        obs = self._obs(self.cell[t_now, :, col].T, self.loaded[t_now, :, col].T, self.busy[t_now, :, col].T,
                        self.delivered[t_now, col])
        nxt = self._obs(self.next_cell[boot_t, :, col].T, self.next_loaded[boot_t, :, col].T,
                        self.next_busy[boot_t, :, col].T, self.next_delivered[boot_t, col])
        act = self.action[t_now, :, col].T.astype(np.int64)  # (N, S*M)

        def per_net(x: np.ndarray) -> np.ndarray:  # (N, S*M, ...) -> (S*N, M, ...)
            y = x.reshape(n, s, m, *x.shape[2:])
            return np.moveaxis(y, 0, 1).reshape(s * n, m, *x.shape[2:])

        order = (np.arange(n)[:, None] + np.arange(1, n)[None, :]) % n  # observer i's partners
        partner = per_net(np.moveaxis(act[order], 1, -1))  # (N, N-1, SM) -> (N, SM, N-1)
        all_act = np.broadcast_to(act.T.reshape(s, 1, m, n), (s, n, m, n)).reshape(s * n, m, n)
        d = obs.shape[-1]
        all_obs = obs.reshape(s, n, m, d).transpose(0, 2, 1, 3).reshape(s, 1, m, n * d)
        next_all = nxt.reshape(s, n, m, d).transpose(0, 2, 1, 3).reshape(s, 1, m, n * d)
        return Batch(
            obs=obs,
            action=per_net(act),
            partner_actions=partner,
            all_actions=np.ascontiguousarray(all_act),
            all_obs=np.broadcast_to(all_obs, (s, n, m, n * d)).reshape(s * n, m, n * d),
            ret=per_net(ret),
            next_obs=nxt,
            next_all_obs=np.broadcast_to(next_all, (s, n, m, n * d)).reshape(s * n, m, n * d),
            discount=np.broadcast_to(discount.reshape(s, 1, m), (s, n, m)).reshape(s * n, m).astype(np.float32),
        )

    def state_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)} | {"steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v)
