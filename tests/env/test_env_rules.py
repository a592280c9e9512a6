"""The task's rules: single-lane exclusion, the excavator, fees, scores, symmetry."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.contract.site import load_site
from trainer.env.task import TaskConfig
from trainer.env.vector import EnvState, VectorEnv

SITE = load_site("default")
G = SITE.graph
IDX = SITE.node_index


def cell(name: str) -> int:
    return next(c for c in range(G.n_cells) if G.cell_name(SITE, c) == name)


def action_to(src: int, dst: int) -> int:
    return 1 + int(np.flatnonzero(G.neighbors[src] == dst)[0])


def place(env: VectorEnv, cells: list[int], loaded: list[bool] | None = None, delivered: int = 0) -> None:
    n = len(cells)
    env.restore_state(
        EnvState(
            np.asarray(cells, dtype=np.int32)[:, None],
            np.asarray(loaded or [False] * n)[:, None],
            np.zeros((n, 1), dtype=np.int32),
            np.asarray([delivered], dtype=np.int32),
            np.zeros(1, dtype=np.int32),
        )
    )


def test_trucks_on_single_lane_cannot_pass() -> None:
    env = VectorEnv(TaskConfig(), 1)
    a, b = cell("J1-J2@2"), cell("J1-J2@3")
    place(env, [a, b])
    env.step(np.asarray([[action_to(a, b)], [action_to(b, a)]]))  # swap: would pass each other
    assert env.state.cell[:, 0].tolist() == [a, b]
    # and meeting in one lane cell is blocked for both (no priority by id)
    c = cell("J1-J2@4")
    place(env, [a, c])
    env.step(np.asarray([[action_to(a, b)], [action_to(c, b)]]))
    assert env.state.cell[:, 0].tolist() == [a, c]


def test_face_to_face_until_one_backs_off() -> None:
    env = VectorEnv(TaskConfig(), 1)
    a, b = cell("J1-J2@2"), cell("J1-J2@3")
    place(env, [a, b])
    for _ in range(5):
        env.step(np.asarray([[action_to(a, b)], [action_to(b, a)]]))
    assert env.state.cell[:, 0].tolist() == [a, b]
    back = action_to(b, cell("J1-J2@4"))
    env.step(np.asarray([[action_to(a, b)], [back]]))  # truck 1 backs off, truck 0 follows
    assert env.state.cell[:, 0].tolist() == [b, cell("J1-J2@4")]


def test_two_lane_allows_passing() -> None:
    env = VectorEnv(TaskConfig(), 1)
    a, b = cell("J1-J3@2"), cell("J1-J3@3")
    place(env, [a, b])
    env.step(np.asarray([[action_to(a, b)], [action_to(b, a)]]))
    assert env.state.cell[:, 0].tolist() == [b, a]


def test_following_on_single_lane_is_allowed() -> None:
    env = VectorEnv(TaskConfig(), 1)
    a, b, c = cell("J1-J2@1"), cell("J1-J2@2"), cell("J1-J2@3")
    place(env, [a, b])
    env.step(np.asarray([[action_to(a, b)], [action_to(b, c)]]))
    assert env.state.cell[:, 0].tolist() == [b, c]


def test_conflict_rule_is_symmetric_in_truck_ids() -> None:
    rng = np.random.default_rng(3)
    env = VectorEnv(TaskConfig(start="random"), 512, seed=5)
    mirror = VectorEnv(TaskConfig(start="random"), 512, seed=5)
    for _ in range(60):
        s = env.clone_state()
        flipped = EnvState(s.cell[::-1].copy(), s.loaded[::-1].copy(), s.timer[::-1].copy(), s.delivered.copy(),
                           s.t.copy())
        mirror.restore_state(flipped)
        acts = rng.integers(0, env.n_actions, (2, 512))
        env.step(acts)
        mirror.step(acts[::-1])
        assert np.array_equal(env.state.cell, mirror.state.cell[::-1])
        assert np.array_equal(env.state.loaded, mirror.state.loaded[::-1])


def test_one_truck_at_a_time_at_the_excavator() -> None:
    rng = np.random.default_rng(0)
    env = VectorEnv(TaskConfig(mode="learn", start="random"), 1024, seed=1, autoreset=True)
    load = IDX["L"]
    for _ in range(300):
        env.step(rng.integers(0, env.n_actions, (2, 1024)))
        at_load = (env.state.cell == load).sum(axis=0)
        assert at_load.max() <= 1
        in_service_at_load = ((env.state.cell == load) & (env.state.timer > 0)).sum(axis=0)
        assert in_service_at_load.max() <= 1


def test_loading_takes_load_steps_and_pays_direct_reward() -> None:
    env = VectorEnv(TaskConfig(step_cost=0.0), 1)
    q, load = IDX["Q"], IDX["L"]
    place(env, [IDX["P"], q])
    wait = np.zeros((2, 1), dtype=np.int64)
    _, r, *_ = env.step(np.asarray([[0], [action_to(q, load)]]))  # arrive at the excavator
    assert r[1, 0] == 0 and env.state.timer[1, 0] == SITE.task.load_steps
    for k in range(SITE.task.load_steps):
        _, r, *_ = env.step(wait)
        assert bool(env.state.loaded[1, 0]) == (k == SITE.task.load_steps - 1)
    assert r[1, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("fee", [0.0, 0.6, 1.0])
def test_fee_accounting_eq11(fee: float) -> None:
    cfg = TaskConfig(fee=fee, step_cost=0.01, mode="learn", start="random")
    env = VectorEnv(cfg, 2048, seed=2, autoreset=True)
    rng = np.random.default_rng(1)
    for _ in range(200):
        before = env.clone_state()
        _, direct = env.transition(before, acts := rng.integers(0, env.n_actions, (2, 2048)))
        _, r, *_ = env.step(acts)
        # each truck: its own direct reward + fee x the others' - step cost (eq. 11)
        expected = direct + fee * (direct.sum(axis=0) - direct) - 0.01
        np.testing.assert_allclose(r, expected, rtol=0, atol=1e-6)
        # and the sum over trucks: direct x (1 + fee (N - 1)) - N x cost
        np.testing.assert_allclose(r.sum(axis=0), direct.sum(axis=0) * (1 + fee) - 0.02, atol=1e-5)


def test_episode_ends_at_target_and_scores_eq12() -> None:
    from trainer.baselines.dispatch import greedy_policy
    from trainer.rollout import episode_score, run_episodes, scores

    steps = run_episodes(TaskConfig(), greedy_policy(SITE), batch=2)
    assert (steps > 0).all()
    assert scores(steps, 200) == [200 - int(s) for s in steps]
    assert episode_score(None) is None and episode_score(-1) is None and episode_score(69) == 131
    env = VectorEnv(TaskConfig(step_limit=5), 1)
    for _ in range(5):
        _, _, term, trunc, _ = env.step(np.zeros((2, 1), dtype=np.int64))
    assert trunc[0] and not term[0]


def test_learning_mode_uses_learning_step_limit() -> None:
    assert VectorEnv(TaskConfig(mode="learn"), 1).step_limit == 10000
    assert VectorEnv(TaskConfig(), 1).step_limit == 200


def test_determinism_under_a_seed() -> None:
    def run(seed: int) -> np.ndarray:
        env = VectorEnv(TaskConfig(start="random", mode="learn"), 256, seed=seed, autoreset=True)
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(100):
            obs, r, *_ = env.step(rng.integers(0, env.n_actions, (2, 256)))
            out.append(r.sum())
        return np.asarray([*out, obs.sum()])

    assert np.array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_bad_actions_are_refused() -> None:
    env = VectorEnv(TaskConfig(), 2)
    with pytest.raises(ValueError, match="actions"):
        env.step(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="actions"):
        env.step(np.full((2, 2), env.n_actions))


def test_any_number_of_trucks() -> None:
    env = VectorEnv(TaskConfig(site="three-trucks", mode="learn"), 64, autoreset=True)
    obs, r, *_ = env.step(np.random.default_rng(0).integers(0, env.n_actions, (3, 64)))
    assert obs.shape == (3, 64, env.obs_dim) and r.shape == (3, 64)
