"""The belief weighting computes study eq. 6 exactly (joint and pairwise critics); the partner network learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.config import TrainConfig
from trainer.maddpg import Learner, belief_marginals, belief_weights, clip_per_network, pairwise_belief_q


def test_eq6_on_a_hand_made_case_both_beliefs() -> None:
    # Q(s, a_s, a_p) for A = 3, one partner
    q = torch.tensor([[1.0, 5.0, 0.0], [4.0, 1.0, 2.0], [0.0, 0.0, 9.0]])  # rows a_s, cols a_p
    p = torch.tensor([0.5, 0.3, 0.2])
    logits = p.log().view(1, 3)  # (N-1, A)
    # expectation, eq. 6 with max inside: sum_p p(a_p) max_s Q(a_s, a_p) = 0.5*4 + 0.3*5 + 0.2*9
    w = belief_weights(logits, "expectation")
    assert torch.allclose(w, p)
    v = (w * q.max(dim=0).values).sum()
    assert torch.isclose(v, torch.tensor(0.5 * 4 + 0.3 * 5 + 0.2 * 9))
    # maximum belief, eq. 7-8: the partner plays argmax p = 0, so V = max_s Q(a_s, 0) = 4
    w = belief_weights(logits, "maximum")
    assert w.tolist() == [1.0, 0.0, 0.0]
    assert (w * q.max(dim=0).values).sum() == 4.0
    # the actor's target: argmax_s sum_p w Q(a_s, a_p)
    expected_q = (q * belief_weights(logits, "expectation")).sum(dim=1)  # rows: 2.0, 2.7, 1.8
    assert torch.allclose(expected_q, torch.tensor([2.0, 2.7, 1.8]))
    assert int(expected_q.argmax()) == 1
    assert int((q * belief_weights(logits, "maximum")).sum(dim=1).argmax()) == 1  # column a_p = 0: 1, 4, 0


def test_joint_belief_over_two_partners_is_the_product() -> None:
    p1 = torch.tensor([0.7, 0.3])
    p2 = torch.tensor([0.1, 0.6, 0.3])[:2] / 0.7
    logits = torch.stack([p1.log(), p2.log()])  # (2 partners, A=2)
    joint = belief_weights(logits, "expectation")
    np.testing.assert_allclose(joint.numpy(), np.outer(p1, p2).ravel(), rtol=1e-6)
    hard = belief_weights(logits, "maximum")
    assert hard.tolist() == [0.0, 1.0, 0.0, 0.0]  # (argmax p1 = 0, argmax p2 = 1) -> index 0*2 + 1


def test_partner_network_learns_a_fixed_partner_policy() -> None:
    torch.manual_seed(0)
    cfg = TrainConfig(hidden=32, lr_partner=3e-3)
    learner = Learner(cfg, swarms=2, n_trucks=2, obs_dim=8, n_actions=4, seeds=[0, 1])
    assert learner.partner is not None and learner.opt_partner is not None
    rng = np.random.default_rng(0)
    for _ in range(400):
        obs = torch.from_numpy(rng.random((4, 64, 8)).astype(np.float32))
        partner = (obs[..., 0] > 0.5).long() * 2 + (obs[..., 1] > 0.5).long()  # a fixed policy of the obs
        logits = learner.partner(obs).view(4, 64, 1, 4)
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, 4), partner.reshape(-1))
        learner.opt_partner.zero_grad()
        loss.backward()
        learner.opt_partner.step()
    obs = torch.from_numpy(rng.random((4, 512, 8)).astype(np.float32))
    truth = (obs[..., 0] > 0.5).long() * 2 + (obs[..., 1] > 0.5).long()
    accuracy = (learner.partner(obs).view(4, 512, 4).argmax(-1) == truth).float().mean()
    assert accuracy > 0.9


def test_gradient_clipping_is_per_network() -> None:
    a = torch.nn.Parameter(torch.zeros(2, 3))
    a.grad = torch.tensor([[3.0, 4.0, 0.0], [0.3, 0.4, 0.0]])  # norms 5 and 0.5
    clip_per_network([a], 1.0)
    np.testing.assert_allclose(a.grad.norm(dim=1).numpy(), [1.0, 0.5], rtol=1e-5)


def test_pairwise_critic_belief_weighting_on_a_hand_made_three_truck_case() -> None:
    # Q_p(o, a_s, a_p) for A = 2 and two partners; rows a_s, columns a_p
    q = torch.tensor([[[1.0, 4.0], [3.0, 0.0]],    # partner 1
                      [[2.0, 0.0], [0.0, 5.0]]])   # partner 2
    p = torch.tensor([[0.75, 0.25], [0.4, 0.6]])
    logits = p.log()  # (N-1, A)
    # expectation: a_s = 0: 0.75*1 + 0.25*4 + 0.4*2 + 0.6*0 = 2.55; a_s = 1: 0.75*3 + 0.6*5 = 5.25
    w = belief_marginals(logits, "expectation")
    torch.testing.assert_close(pairwise_belief_q(q, w), torch.tensor([2.55, 5.25]))
    # maximum: partner 1 plays 0, partner 2 plays 1: a_s = 0: 1 + 0, a_s = 1: 3 + 5
    w = belief_marginals(logits, "maximum")
    assert w.tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert pairwise_belief_q(q, w).tolist() == [1.0, 8.0]
    # eq. 10's belief-weighted Q over the joint partner actions, for the critic the pairwise terms sum to
    joint_q = (q[0].unsqueeze(-1) + q[1].unsqueeze(-2)).flatten(-2)  # (A_s, A^2): Q_1[a_s, a1] + Q_2[a_s, a2]
    for belief in ("expectation", "maximum"):
        joint = (joint_q * belief_weights(logits, belief)).sum(dim=-1)
        torch.testing.assert_close(pairwise_belief_q(q, belief_marginals(logits, belief)), joint)
    # the critic target's value: eq. 6 exactly under the maximum belief (max_s of the weighted sum = 8) ...
    hard = belief_weights(logits, "maximum")
    assert float((hard * joint_q.max(dim=0).values).sum()) == 8.0
    # ... and under the expectation belief the max outside (5.25) is below eq. 6's max inside (5.85)
    soft = belief_weights(logits, "expectation")
    inside = float((soft * joint_q.max(dim=0).values).sum())
    assert inside == pytest.approx(0.3 * 3 + 0.45 * 8 + 0.1 * 6 + 0.15 * 5)
    assert float(pairwise_belief_q(q, belief_marginals(logits, "expectation")).max()) < inside


@pytest.mark.parametrize(("trucks", "form", "heads"), [(2, "joint", 5**2), (3, "pairwise", 2 * 5**2),
                                                        (8, "pairwise", 7 * 5**2)])
def test_critic_form_by_truck_count(trucks: int, form: str, heads: int) -> None:
    learner = Learner(TrainConfig(hidden=8), swarms=1, n_trucks=trucks, obs_dim=6, n_actions=5, seeds=[0])
    assert learner.critic_form == form
    assert learner.critic.sizes[-1] == heads


def test_pairwise_critic_fits_a_fixed_batch() -> None:
    from trainer.replay import Batch

    k, m, n, a, d = 3, 32, 3, 4, 6  # one swarm of three trucks
    rng = np.random.default_rng(0)
    act = rng.integers(0, a, size=(k, m))
    partner = rng.integers(0, a, size=(k, m, n - 1))
    obs = rng.random((k, m, d)).astype(np.float32)
    batch = Batch(obs=obs, action=act, partner_actions=partner, all_actions=np.zeros((k, m, n), dtype=np.int64),
                  all_obs=np.zeros((k, m, n * d), np.float32), ret=(act == partner[..., 0]).astype(np.float32),
                  next_obs=obs, next_all_obs=np.zeros((k, m, n * d), np.float32),
                  discount=np.zeros((k, m), np.float32))
    learner = Learner(TrainConfig(hidden=32, critic="pairwise"), 1, n, d, a, [0])
    first = learner.update(batch)
    for _ in range(300):
        last = learner.update(batch)
    assert last["critic_loss"][0] < 0.2 * first["critic_loss"][0]
    assert last["partner_loss"][0] < first["partner_loss"][0]
