"""The belief weighting computes study eq. 6 exactly; the partner network learns a partner's policy."""

from __future__ import annotations

import numpy as np
import torch

from trainer.config import TrainConfig
from trainer.maddpg import Learner, belief_weights, clip_per_network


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
