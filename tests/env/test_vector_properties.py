"""Stepping B environments at once equals stepping each alone; the optimum replays."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test

from onboard.contract.observation import LAYOUT_VERSION, decode, encode
from onboard.contract.site import load_site
from trainer.baselines.dispatch import greedy_policy, shortest_path_policy
from trainer.env import parallel_env
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv
from trainer.planning.optimal import solve
from trainer.rollout import run_episodes


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    site=st.sampled_from(["default", "three-trucks", "two-bottlenecks"]),
    batch=st.integers(1, 9),
)
def test_batched_equals_one_at_a_time(seed: int, site: str, batch: int) -> None:
    cfg = TaskConfig(site=site, start="random", mode="learn", fee=0.6)
    big = VectorEnv(cfg, batch, seed=seed)
    singles = []
    for b in range(batch):
        env = VectorEnv(cfg, 1)
        env.restore_state(big.state.take(np.asarray([b])))
        singles.append(env)
    rng = np.random.default_rng(seed)
    for _ in range(40):
        acts = rng.integers(0, big.n_actions, (big.n_trucks, batch))
        obs, r, term, trunc, _ = big.step(acts)
        for b, env in enumerate(singles):
            o1, r1, t1, tr1, _ = env.step(acts[:, b : b + 1])
            np.testing.assert_array_equal(o1[:, 0], obs[:, b])
            np.testing.assert_array_equal(r1[:, 0], r[:, b])
            assert t1[0] == term[b] and tr1[0] == trunc[b]


def test_pettingzoo_parallel_api() -> None:
    parallel_api_test(parallel_env(), num_cycles=300)
    parallel_api_test(parallel_env("three-trucks", fee=0.6, mode="learn"), num_cycles=100)


def test_observation_round_trip() -> None:
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 19, (2, 50))
    loaded = rng.random((2, 50)) < 0.5
    busy = rng.random((2, 50)) < 0.5
    rem = rng.integers(0, 9, 50)
    obs = encode(cells, loaded, busy, rem, 8, 19)
    assert obs.shape == (2, 50, 2 * 21 + 1) and LAYOUT_VERSION == 1
    c, ld, bz, frac = decode(obs[1], 19, 2)  # truck 1 sees itself first, then truck 0
    np.testing.assert_array_equal(c, cells[::-1])
    np.testing.assert_array_equal(ld, loaded[::-1])
    np.testing.assert_array_equal(bz, busy[::-1])
    np.testing.assert_allclose(frac, rem / 8)


def test_optimal_plan_replays_in_exactly_optimal_steps() -> None:
    for site in ("default", "two-bottlenecks"):
        result = solve(TaskConfig(site=site))
        assert result.exact and result.optimal_steps == len(result.plan)
        env = VectorEnv(TaskConfig(site=site), 1)
        for k, joint in enumerate(result.plan):
            _, _, term, _, _ = env.step(np.asarray(joint)[:, None])
            assert bool(term[0]) == (k == len(result.plan) - 1)
        assert env.state.t[0] == result.optimal_steps


def test_exact_search_reports_bounds_when_out_of_reach() -> None:
    result = solve(TaskConfig(site="three-trucks"), max_states=20_000, upper_bound=55)
    assert not result.exact and result.optimal_steps is None
    exact = solve(TaskConfig(site="two-bottlenecks"))
    bound = solve(TaskConfig(site="two-bottlenecks"), max_states=100).lower_bound
    assert 0 < bound <= exact.optimal_steps
    assert result.as_json()["lower_bound"] <= 55


def test_cooperation_pays_on_the_default_site() -> None:
    site = load_site("default")
    opt = solve(TaskConfig()).optimal_steps
    selfish = run_episodes(TaskConfig(), shortest_path_policy(site))[0]
    greedy = run_episodes(TaskConfig(), greedy_policy(site))[0]
    assert selfish < 0 or selfish >= 1.25 * opt  # never yielding deadlocks (or is >= 25 % slower)
    assert greedy > 0  # the yield rule finishes
    assert greedy >= opt
