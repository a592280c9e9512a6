"""The game-theoretic MA-DDPG update of the study, for many trucks of many swarms at once.

Per truck (network index ``k = swarm * N + truck``), three networks, each seeing
only that truck's own observation ``o`` (and, in training, the partner actions
the truck observed — never another truck's parameters or critic):

* the self-action network (actor) ``pi(a_s | o)``, categorical over the actions;
* the partner-action estimation network ``p(a_p | o)``, one categorical per partner;
* the critic ``Q(o, a_s, a_p)``: one head with ``A^N`` outputs, an entry per
  (own action, partner actions) — eq. 9's ``Q(s, mu_s(s), mu_p(s))``.

The belief ``w(p(a_p))`` sits between the partner estimate and the critic
(study eq. 6-8):

* ``expectation``: ``w = p(a_p)`` (joint = product of the partners' marginals);
* ``maximum``: ``w = delta(a_p - argmax p(a_p))`` (eq. 7-8).

Training targets (study section 3.2):

* partner network: categorical cross-entropy on the partner actions observed;
* critic: MSE to ``y = R_n + gamma^n * V(o')`` with target networks, where
  ``V(o') = sum_{a_p} w(p(a_p | o')) max_{a_s} Q'(o', a_s, a_p)`` — eq. 6 with the
  max inside the integral, as the study writes it; ``R_n`` is the n-step return
  (``n_step: 1`` gives the study's one-step Bellman form);
* actor: categorical cross-entropy toward ``argmax_{a_s} sum_{a_p} w(a_p) Q(o, a_s, a_p)``,
  the action that maximises the belief-weighted Q (eq. 10: ``mu_s = argmax Q``).

Two baselines share the batching: ``iddpg`` (critic ``Q(o, a_s)``, no partner
network) and ``maddpg-central`` (Lowe et al. 2017: a centralised critic over all
observations and actions, actors trained through it with Gumbel-softmax).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.config import TrainConfig
from trainer.nets import BatchedMLP, soft_update
from trainer.replay import Batch


def clip_per_network(params: list[nn.Parameter], max_norm: float) -> None:
    """Gradient-norm clipping for each of the K batched networks separately."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    k = grads[0].shape[0]
    sq = torch.zeros(k)
    for g in grads:
        sq += g.reshape(k, -1).pow(2).sum(dim=1)
    scale = (max_norm / (sq.sqrt() + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(k, *([1] * (g.dim() - 1))))


def belief_weights(partner_logits: torch.Tensor, belief: str) -> torch.Tensor:
    """Joint belief over the partners' actions, ``(..., A^(N-1))`` (study eq. 6-8).

    ``partner_logits``: ``(..., N-1, A)``. Expectation: the product of the
    partners' estimated probabilities. Maximum: 1 at every partner's argmax, 0 elsewhere.
    """
    if belief == "expectation":
        marg = partner_logits.softmax(dim=-1)  # w = p(a_p)
    else:
        marg = F.one_hot(partner_logits.argmax(dim=-1), partner_logits.shape[-1]).to(partner_logits.dtype)  # eq. 7
    joint = marg[..., 0, :]
    for j in range(1, marg.shape[-2]):
        joint = (joint.unsqueeze(-1) * marg[..., j, :].unsqueeze(-2)).flatten(-2)
    return joint


class Learner:
    """All networks of ``swarms x trucks`` trucks, their optimisers, and the update step."""

    def __init__(self, cfg: TrainConfig, swarms: int, n_trucks: int, obs_dim: int, n_actions: int,
                 seeds: list[int]) -> None:
        self.cfg = cfg
        self.s, self.n, self.d, self.a = swarms, n_trucks, obs_dim, n_actions
        self.k = swarms * n_trucks
        gens = [torch.Generator().manual_seed(seeds[i // n_trucks] * 1000 + i % n_trucks) for i in range(self.k)]
        h = cfg.hidden
        self.actor = BatchedMLP(self.k, [obs_dim, h, h, n_actions], gens)
        if cfg.algo == "ma-ddpg":
            self.partner = BatchedMLP(self.k, [obs_dim, h, h, (n_trucks - 1) * n_actions], gens)
            self.critic = BatchedMLP(self.k, [obs_dim, h, h, n_actions**n_trucks], gens)
        elif cfg.algo == "iddpg":
            self.partner = None
            self.critic = BatchedMLP(self.k, [obs_dim, h, h, n_actions], gens)
        else:  # maddpg-central: Q_i(o_1..o_N, a_1..a_N) -> scalar
            self.partner = None
            self.critic = BatchedMLP(self.k, [n_trucks * (obs_dim + n_actions), h, h, 1], gens)
        self.critic_target = copy.deepcopy(self.critic)
        self.actor_target = copy.deepcopy(self.actor)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic)
        self.opt_partner = (
            torch.optim.Adam(self.partner.parameters(), lr=cfg.lr_partner) if self.partner is not None else None
        )
        self.updates = 0

    # ----------------------------------------------------------------- acting
    def set_lr_scale(self, scale: float) -> None:
        cfg = self.cfg
        for opt, lr in ((self.opt_actor, cfg.lr_actor), (self.opt_critic, cfg.lr_critic),
                        (self.opt_partner, cfg.lr_partner)):
            if opt is not None:
                for group in opt.param_groups:
                    group["lr"] = lr * scale

    def act(self, obs: np.ndarray, eps: float | np.ndarray, rng: np.random.Generator,
            greedy: bool = False) -> np.ndarray:
        """Actions ``(N, S*E)`` for observations ``(N, S*E, D)`` (truck-major); ``eps`` scalar or per env."""
        n, b, d = obs.shape
        e = b // self.s
        x = torch.from_numpy(np.ascontiguousarray(obs.reshape(n, self.s, e, d).transpose(1, 0, 2, 3)))
        with torch.no_grad():
            logits = self.actor(x.reshape(self.k, e, d))  # (K, E, A)
        if greedy:
            a = logits.argmax(dim=-1).numpy()
        else:
            p = logits.softmax(dim=-1).numpy().astype(np.float64)
            u = rng.random((self.k, e, 1))
            a = (p.cumsum(axis=-1) < u).sum(axis=-1).clip(max=self.a - 1)  # sample from pi(a|o)
            eps_env = np.broadcast_to(np.asarray(eps, dtype=np.float64), (b,)).reshape(self.s, 1, e)
            explore = rng.random((self.k, e)) < np.broadcast_to(eps_env, (self.s, n, e)).reshape(self.k, e)
            a = np.where(explore, rng.integers(0, self.a, size=(self.k, e)), a)
        return a.reshape(self.s, n, e).transpose(1, 0, 2).reshape(n, b)

    # ----------------------------------------------------------------- update
    def update(self, batch: Batch) -> dict[str, float]:
        cfg = self.cfg
        obs = torch.from_numpy(batch.obs)
        nxt = torch.from_numpy(batch.next_obs)
        act = torch.from_numpy(batch.action)
        ret = torch.from_numpy(batch.ret)
        disc = torch.from_numpy(batch.discount)
        if cfg.algo == "ma-ddpg":
            info = self._update_ma_ddpg(obs, nxt, act, torch.from_numpy(batch.partner_actions), ret, disc)
        elif cfg.algo == "iddpg":
            info = self._update_iddpg(obs, nxt, act, ret, disc)
        else:
            info = self._update_central(batch, obs, ret, disc)
        soft_update(self.critic_target, self.critic, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        self.updates += 1
        return info

    def _step(self, opt: torch.optim.Optimizer, net: nn.Module, loss: torch.Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        clip_per_network(list(net.parameters()), self.cfg.grad_clip)
        opt.step()

    def _actor_step(self, obs: torch.Tensor, q_s: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the actor toward the action maximising ``q_s`` ``(K, M, A)`` (eq. 10)."""
        logits = self.actor(obs)
        if self.cfg.actor_loss == "cross-entropy":
            target = F.one_hot(q_s.argmax(dim=-1), self.a).to(logits.dtype)
        else:
            target = (q_s / self.cfg.actor_temperature).softmax(dim=-1)
        loss = -(target * logits.log_softmax(dim=-1)).sum(dim=-1).mean(dim=1).sum()
        self._step(self.opt_actor, self.actor, loss)
        return loss.detach() / self.k

    def _update_ma_ddpg(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor, partner_act: torch.Tensor,
                        ret: torch.Tensor, disc: torch.Tensor) -> dict[str, float]:
        k, m = act.shape
        a, n = self.a, self.n
        ap = a ** (n - 1)
        # partner-action estimation network: cross-entropy on the partner actions observed
        assert self.partner is not None and self.opt_partner is not None
        p_logits = self.partner(obs).view(k, m, n - 1, a)
        partner_loss = F.cross_entropy(p_logits.reshape(-1, a), partner_act.reshape(-1), reduction="none")
        partner_loss = partner_loss.view(k, -1).mean(dim=1).sum()
        self._step(self.opt_partner, self.partner, partner_loss)

        # critic: y = R_n + gamma^n sum_{a_p} w(p(a_p|o')) max_{a_s} Q'(o', a_s, a_p)      (eq. 6)
        with torch.no_grad():
            w_next = belief_weights(self.partner(nxt).view(k, m, n - 1, a), self.cfg.belief)  # (K, M, A^(N-1))
            q_next = self.critic_target(nxt).view(k, m, a, ap)
            v_next = (w_next * q_next.max(dim=2).values).sum(dim=-1)
            y = ret + disc * v_next
        joint_p = torch.zeros(k, m, dtype=torch.long)
        for j in range(n - 1):
            joint_p = joint_p * a + partner_act[..., j]
        q_all = self.critic(obs).view(k, m, a, ap)
        q_taken = q_all.gather(2, act.view(k, m, 1, 1).expand(k, m, 1, ap)).squeeze(2)
        q_taken = q_taken.gather(2, joint_p.unsqueeze(-1)).squeeze(-1)
        critic_loss = (q_taken - y).pow(2).mean(dim=1).sum()
        self._step(self.opt_critic, self.critic, critic_loss)

        # actor: toward argmax_{a_s} sum_{a_p} w(a_p) Q(o, a_s, a_p)                     (eq. 10)
        # (this step's critic and partner outputs, taken before their updates: two forward passes saved)
        with torch.no_grad():
            w = belief_weights(p_logits.detach(), self.cfg.belief)
            q_s = (q_all.detach() * w.unsqueeze(2)).sum(dim=-1)
        actor_loss = self._actor_step(obs, q_s)
        return {
            "critic_loss": float(critic_loss.detach()) / k,
            "partner_loss": float(partner_loss.detach()) / k,
            "actor_loss": float(actor_loss.detach()),
            "q_mean": float(q_taken.detach().mean()),
        }

    def _update_iddpg(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor, ret: torch.Tensor,
                      disc: torch.Tensor) -> dict[str, float]:
        with torch.no_grad():
            y = ret + disc * self.critic_target(nxt).max(dim=-1).values
        q_full = self.critic(obs)
        q = q_full.gather(2, act.unsqueeze(-1)).squeeze(-1)
        critic_loss = (q - y).pow(2).mean(dim=1).sum()
        self._step(self.opt_critic, self.critic, critic_loss)
        actor_loss = self._actor_step(obs, q_full.detach())  # toward argmax_a Q(o, a)
        return {"critic_loss": float(critic_loss.detach()) / self.k, "actor_loss": float(actor_loss),
                "q_mean": float(q.detach().mean())}

    def _update_central(self, batch: Batch, obs: torch.Tensor, ret: torch.Tensor,
                        disc: torch.Tensor) -> dict[str, float]:
        k, m = ret.shape
        s, n, a = self.s, self.n, self.a
        all_obs = torch.from_numpy(batch.all_obs)
        next_all = torch.from_numpy(batch.next_all_obs)
        all_act = F.one_hot(torch.from_numpy(batch.all_actions), a).float().flatten(-2)  # (K, M, N*A)

        def per_swarm(x: torch.Tensor) -> torch.Tensor:  # (K, M, A) of every truck -> (K, M, N*A) per swarm
            x = x.view(s, n, m, a).permute(0, 2, 1, 3).reshape(s, 1, m, n * a)
            return x.expand(s, n, m, n * a).reshape(k, m, n * a)

        with torch.no_grad():
            next_act = F.one_hot(self.actor_target(torch.from_numpy(batch.next_obs)).argmax(-1), a).float()
            y = ret + disc * self.critic_target(torch.cat([next_all, per_swarm(next_act)], -1)).squeeze(-1)
        q = self.critic(torch.cat([all_obs, all_act], -1)).squeeze(-1)
        critic_loss = (q - y).pow(2).mean(dim=1).sum()
        self._step(self.opt_critic, self.critic, critic_loss)

        # actor i: replace its own action by a Gumbel-softmax sample and ascend Q_i (Lowe et al. 2017)
        logits = self.actor(obs)
        soft = F.gumbel_softmax(logits, tau=1.0, hard=True)
        mine = torch.eye(n).repeat(s, 1).view(k, 1, n, 1)  # which slot of the joint action is truck i's
        joint = all_act.view(k, m, n, a) * (1 - mine) + per_swarm(soft).view(k, m, n, a) * mine
        actor_loss = -self.critic(torch.cat([all_obs, joint.flatten(-2)], -1)).mean(dim=1).sum()
        actor_loss = actor_loss + 1e-3 * logits.pow(2).mean(dim=(1, 2)).sum()
        self.opt_critic.zero_grad(set_to_none=True)
        self._step(self.opt_actor, self.actor, actor_loss)
        return {"critic_loss": float(critic_loss.detach()) / k, "actor_loss": float(actor_loss.detach()) / k,
                "q_mean": float(q.detach().mean())}

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        out = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "updates": self.updates,
        }
        if self.partner is not None and self.opt_partner is not None:
            out["partner"] = self.partner.state_dict()
            out["opt_partner"] = self.opt_partner.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.updates = state["updates"]
        if self.partner is not None and self.opt_partner is not None:
            self.partner.load_state_dict(state["partner"])
            self.opt_partner.load_state_dict(state["opt_partner"])
