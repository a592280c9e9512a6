"""The game-theoretic MA-DDPG update of the study, for many trucks of many swarms at once.

Per truck (network index ``k = swarm * N + truck``), three networks, each seeing
only that truck's own observation ``o`` (and, in training, the partner actions
the truck observed — never another truck's parameters or critic):

* the self-action network (actor) ``pi(a_s | o)``, categorical over the actions;
* the partner-action estimation network ``p(a_p | o)``, one categorical per partner;
* the critic, in one of two forms (``TrainConfig.critic``):

  - ``joint`` (the study's, the default at N = 2): ``Q(o, a_s, a_p)``, one head
    with ``A^N`` outputs, an entry per (own action, partner actions) — eq. 9's
    ``Q(s, mu_s(s), mu_p(s))``;
  - ``pairwise`` (the default at N > 2): ``Q(o, a_s, a_-s) = sum_p Q_p(o, a_s, a_p)``,
    one ``A x A`` table per partner ``p``, ``(N-1) A^2`` outputs instead of ``A^N``.

The belief ``w(p(a_p))`` sits between the partner estimate and the critic
(study eq. 6-8), one marginal per partner:

* ``expectation``: ``w_p = p(a_p)`` (joint = product of the partners' marginals);
* ``maximum``: ``w_p = delta(a_p - argmax p(a_p))`` (eq. 7-8).

Training targets (study section 3.2):

* partner network: categorical cross-entropy on the partner actions observed;
* critic: MSE to ``y = R_n + gamma^n * V(o')`` with target networks (``R_n`` the
  n-step return; ``n_step: 1`` gives the study's one-step Bellman form), where

  - joint (eq. 6, the max inside the integral, as the study writes it):
    ``V(o') = sum_{a_p} w(p(a_p | o')) max_{a_s} Q'(o', a_s, a_p)``;
  - pairwise: ``V(o') = max_{a_s} sum_p sum_{a_p} w_p(a_p | o') Q'_p(o', a_s, a_p)``.
    Under the maximum belief the integral has a single point, so this is eq. 6
    exactly. Under the expectation belief the max sits outside the sum: eq. 6's
    max inside would need every joint partner action, ``A^(N-1)`` of them, the
    very growth the factoring removes. Outside is the expected-SARSA form, a lower
    bound on eq. 6's value (Jensen), so it does not add to Q's overestimation.
* actor: categorical cross-entropy toward ``argmax_{a_s} sum_{a_p} w(a_p) Q(o, a_s, a_p)``,
  the action that maximises the belief-weighted Q (eq. 10: ``mu_s = argmax Q``).
  For the pairwise critic and a product belief this sum is, exactly,
  ``sum_p sum_{a_p} w_p(a_p) Q_p(o, a_s, a_p)`` (the other partners' weights sum
  to one), so eq. 10 costs ``(N-1) A^2``, not ``A^N``.

Why pairwise terms: a truck's value of its own action depends on each partner
mainly through that partner's action (who takes the excavator, who enters the
single lane first), and the study's belief is a per-partner object (a partner
network head per partner). A sum of pairwise terms keeps one weighting per
partner, is exact for the N = 2 case (one term, the study's joint critic), and
grows linearly with the trucks. What it cannot represent is a three-way
interaction (two partners' actions mattering only together); those reach the
critic through the observation, which holds every partner's place.

Two baselines share the batching: ``iddpg`` (critic ``Q(o, a_s)``, no partner
network) and ``maddpg-central`` (Lowe et al. 2017: a centralised critic over all
observations and actions, actors trained through it with Gumbel-softmax).

Nothing crosses between swarms: every loss is a sum of per-network terms (so
each network's gradient is its own), the clipping is per network, and each
swarm draws its exploration, replay and Gumbel noise from its own generators
(:mod:`trainer.train` seeds them from the swarm's seed alone).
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


def belief_marginals(partner_logits: torch.Tensor, belief: str) -> torch.Tensor:
    """Each partner's belief weights ``w_p(a_p)``, ``(..., N-1, A)`` for logits ``(..., N-1, A)`` (eq. 6-8)."""
    if belief == "expectation":
        return partner_logits.softmax(dim=-1)  # w = p(a_p)
    return F.one_hot(partner_logits.argmax(dim=-1), partner_logits.shape[-1]).to(partner_logits.dtype)  # eq. 7


def belief_weights(partner_logits: torch.Tensor, belief: str) -> torch.Tensor:
    """Joint belief over the partners' actions, ``(..., A^(N-1))`` (study eq. 6-8).

    ``partner_logits``: ``(..., N-1, A)``. Expectation: the product of the
    partners' estimated probabilities. Maximum: 1 at every partner's argmax, 0 elsewhere.
    """
    marg = belief_marginals(partner_logits, belief)
    joint = marg[..., 0, :]
    for j in range(1, marg.shape[-2]):
        joint = (joint.unsqueeze(-1) * marg[..., j, :].unsqueeze(-2)).flatten(-2)
    return joint


def pairwise_belief_q(q_pairs: torch.Tensor, marginals: torch.Tensor) -> torch.Tensor:
    """``sum_p sum_{a_p} w_p(a_p) Q_p(o, a_s, a_p)``, ``(..., A)``, for ``q_pairs`` ``(..., N-1, A_s, A_p)`` and
    per-partner weights ``(..., N-1, A_p)``: the pairwise critic's belief-weighted value of each own action."""
    return (q_pairs * marginals.unsqueeze(-2)).sum(dim=-1).sum(dim=-2)


def critic_form(cfg: TrainConfig, n_trucks: int) -> str:
    """``joint`` or ``pairwise``: the config's choice, ``auto`` being the study's joint critic at N <= 2."""
    if cfg.critic != "auto":
        return cfg.critic
    return "joint" if n_trucks <= 2 else "pairwise"


def _hard_gumbel_softmax(logits: torch.Tensor, gens: list[torch.Generator]) -> torch.Tensor:
    """``F.gumbel_softmax(logits, hard=True)`` with swarm ``s``'s noise drawn from ``gens[s]``: logits
    ``(S*N, M, A)``; each swarm's draw is the same whatever swarms it is batched with."""
    s = len(gens)
    shape = (logits.shape[0] // s, *logits.shape[1:])
    noise = torch.cat([torch.empty(shape).exponential_(generator=g) for g in gens])
    soft = (logits - noise.log()).softmax(dim=-1)
    hard = F.one_hot(soft.argmax(dim=-1), logits.shape[-1]).to(soft.dtype)
    return hard - soft.detach() + soft


class Learner:
    """All networks of ``swarms x trucks`` trucks, their optimisers, and the update step."""

    def __init__(self, cfg: TrainConfig, swarms: int, n_trucks: int, obs_dim: int, n_actions: int,
                 seeds: list[int]) -> None:
        self.cfg = cfg
        self.s, self.n, self.d, self.a = swarms, n_trucks, obs_dim, n_actions
        self.k = swarms * n_trucks
        self.critic_form = critic_form(cfg, n_trucks)
        gens = [torch.Generator().manual_seed(seeds[i // n_trucks] * 1000 + i % n_trucks) for i in range(self.k)]
        # the Gumbel noise of the central baseline's actors, one stream per swarm
        self.noise = [torch.Generator().manual_seed(seed * 1000 + 999) for seed in seeds]
        h = cfg.hidden
        self.actor = BatchedMLP(self.k, [obs_dim, h, h, n_actions], gens)
        if cfg.algo == "ma-ddpg":
            self.partner = BatchedMLP(self.k, [obs_dim, h, h, (n_trucks - 1) * n_actions], gens)
            heads = n_actions**n_trucks if self.critic_form == "joint" else (n_trucks - 1) * n_actions**2
            self.critic = BatchedMLP(self.k, [obs_dim, h, h, heads], gens)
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

    def act(self, obs: np.ndarray, eps: float | np.ndarray, rngs: list[np.random.Generator] | None,
            greedy: bool = False) -> np.ndarray:
        """Actions ``(N, S*E)`` for observations ``(N, S*E, D)`` (truck-major); ``eps`` scalar or per env.

        ``rngs``: one generator per swarm (unused when ``greedy``); swarm ``s`` draws its ``3 x N x E``
        uniforms (sample, explore?, random action) from ``rngs[s]`` alone.
        """
        n, b, d = obs.shape
        e = b // self.s
        x = torch.from_numpy(np.ascontiguousarray(obs.reshape(n, self.s, e, d).transpose(1, 0, 2, 3)))
        with torch.no_grad():
            logits = self.actor(x.reshape(self.k, e, d))  # (K, E, A)
        if greedy:
            a = logits.argmax(dim=-1).numpy()
        else:
            assert rngs is not None and len(rngs) == self.s
            p = logits.softmax(dim=-1).numpy().astype(np.float64)
            u = np.stack([g.random((3, n, e)) for g in rngs], axis=1).reshape(3, self.k, e)
            a = (p.cumsum(axis=-1) < u[0, ..., None]).sum(axis=-1).clip(max=self.a - 1)  # sample from pi(a|o)
            eps_env = np.broadcast_to(np.asarray(eps, dtype=np.float64), (b,)).reshape(self.s, 1, e)
            explore = u[1] < np.broadcast_to(eps_env, (self.s, n, e)).reshape(self.k, e)
            a = np.where(explore, (u[2] * self.a).astype(np.int64).clip(max=self.a - 1), a)
        return a.reshape(self.s, n, e).transpose(1, 0, 2).reshape(n, b)

    # ----------------------------------------------------------------- update
    def update(self, batch: Batch) -> dict[str, np.ndarray]:
        """One gradient step of every network; each loss is returned per swarm, ``(S,)``, the mean of its trucks."""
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
        return {name: loss.detach().view(self.s, self.n).mean(dim=1).numpy() for name, loss in info.items()}

    def _step(self, opt: torch.optim.Optimizer, net: nn.Module, loss: torch.Tensor) -> None:
        """Descend the sum of the per-network losses ``(K,)``: network k's gradient is its own loss's."""
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        clip_per_network(list(net.parameters()), self.cfg.grad_clip)
        opt.step()

    def _actor_step(self, obs: torch.Tensor, q_s: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the actor toward the action maximising ``q_s`` ``(K, M, A)`` (eq. 10)."""
        logits = self.actor(obs)
        if self.cfg.actor_loss == "cross-entropy":
            target = F.one_hot(q_s.argmax(dim=-1), self.a).to(logits.dtype)
        else:
            target = (q_s / self.cfg.actor_temperature).softmax(dim=-1)
        loss = -(target * logits.log_softmax(dim=-1)).sum(dim=-1).mean(dim=1)
        self._step(self.opt_actor, self.actor, loss)
        return loss

    def _update_ma_ddpg(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor, partner_act: torch.Tensor,
                        ret: torch.Tensor, disc: torch.Tensor) -> dict[str, torch.Tensor]:
        k, m = act.shape
        a, n = self.a, self.n
        # partner-action estimation network: cross-entropy on the partner actions observed
        assert self.partner is not None and self.opt_partner is not None
        p_logits = self.partner(obs).view(k, m, n - 1, a)
        partner_loss = F.cross_entropy(p_logits.reshape(-1, a), partner_act.reshape(-1), reduction="none")
        partner_loss = partner_loss.view(k, -1).mean(dim=1)
        self._step(self.opt_partner, self.partner, partner_loss)
        with torch.no_grad():
            next_logits = self.partner(nxt).view(k, m, n - 1, a)
        if self.critic_form == "joint":
            critic_loss, q_s = self._joint_critic_step(obs, nxt, act, partner_act, ret, disc, p_logits,
                                                       next_logits)
        else:
            critic_loss, q_s = self._pairwise_critic_step(obs, nxt, act, partner_act, ret, disc, p_logits,
                                                          next_logits)
        actor_loss = self._actor_step(obs, q_s)
        return {"critic_loss": critic_loss, "partner_loss": partner_loss, "actor_loss": actor_loss}

    def _joint_critic_step(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor, partner_act: torch.Tensor,
                           ret: torch.Tensor, disc: torch.Tensor, p_logits: torch.Tensor,
                           next_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The study's critic ``Q(o, a_s, a_p)`` over joint partner actions: its loss ``(K,)`` and the actor's
        belief-weighted Q ``(K, M, A)``."""
        k, m = act.shape
        a, n = self.a, self.n
        ap = a ** (n - 1)
        # critic: y = R_n + gamma^n sum_{a_p} w(p(a_p|o')) max_{a_s} Q'(o', a_s, a_p)      (eq. 6)
        with torch.no_grad():
            w_next = belief_weights(next_logits, self.cfg.belief)  # (K, M, A^(N-1))
            q_next = self.critic_target(nxt).view(k, m, a, ap)
            y = ret + disc * (w_next * q_next.max(dim=2).values).sum(dim=-1)
        joint_p = torch.zeros(k, m, dtype=torch.long)
        for j in range(n - 1):
            joint_p = joint_p * a + partner_act[..., j]
        q_all = self.critic(obs).view(k, m, a, ap)
        q_taken = q_all.gather(2, act.view(k, m, 1, 1).expand(k, m, 1, ap)).squeeze(2)
        q_taken = q_taken.gather(2, joint_p.unsqueeze(-1)).squeeze(-1)
        critic_loss = (q_taken - y).pow(2).mean(dim=1)
        self._step(self.opt_critic, self.critic, critic_loss)
        # actor: toward argmax_{a_s} sum_{a_p} w(a_p) Q(o, a_s, a_p)                     (eq. 10)
        # (this step's critic and partner outputs, taken before their updates: two forward passes saved)
        with torch.no_grad():
            w = belief_weights(p_logits.detach(), self.cfg.belief)
            q_s = (q_all.detach() * w.unsqueeze(2)).sum(dim=-1)
        return critic_loss, q_s

    def _pairwise_critic_step(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor,
                              partner_act: torch.Tensor, ret: torch.Tensor, disc: torch.Tensor,
                              p_logits: torch.Tensor, next_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The factored critic ``sum_p Q_p(o, a_s, a_p)``: its loss ``(K,)`` and the actor's belief-weighted Q."""
        k, m = act.shape
        a, n = self.a, self.n
        # critic: y = R_n + gamma^n max_{a_s} sum_p sum_{a_p} w_p(a_p|o') Q'_p(o', a_s, a_p)
        with torch.no_grad():
            q_next = self.critic_target(nxt).view(k, m, n - 1, a, a)
            v_next = pairwise_belief_q(q_next, belief_marginals(next_logits, self.cfg.belief)).max(dim=-1).values
            y = ret + disc * v_next
        q_all = self.critic(obs).view(k, m, n - 1, a, a)
        own = q_all.gather(3, act.view(k, m, 1, 1, 1).expand(k, m, n - 1, 1, a)).squeeze(3)  # (K, M, N-1, A_p)
        q_taken = own.gather(3, partner_act.unsqueeze(-1)).squeeze(-1).sum(dim=-1)  # sum_p Q_p(o, a_s, a_p)
        critic_loss = (q_taken - y).pow(2).mean(dim=1)
        self._step(self.opt_critic, self.critic, critic_loss)
        # actor: eq. 10 with the product belief, exactly: argmax_{a_s} sum_p sum_{a_p} w_p(a_p) Q_p(o, a_s, a_p)
        with torch.no_grad():
            q_s = pairwise_belief_q(q_all.detach(), belief_marginals(p_logits.detach(), self.cfg.belief))
        return critic_loss, q_s

    def _update_iddpg(self, obs: torch.Tensor, nxt: torch.Tensor, act: torch.Tensor, ret: torch.Tensor,
                      disc: torch.Tensor) -> dict[str, torch.Tensor]:
        with torch.no_grad():
            y = ret + disc * self.critic_target(nxt).max(dim=-1).values
        q_full = self.critic(obs)
        q = q_full.gather(2, act.unsqueeze(-1)).squeeze(-1)
        critic_loss = (q - y).pow(2).mean(dim=1)
        self._step(self.opt_critic, self.critic, critic_loss)
        actor_loss = self._actor_step(obs, q_full.detach())  # toward argmax_a Q(o, a)
        return {"critic_loss": critic_loss, "actor_loss": actor_loss}

    def _update_central(self, batch: Batch, obs: torch.Tensor, ret: torch.Tensor,
                        disc: torch.Tensor) -> dict[str, torch.Tensor]:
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
        critic_loss = (q - y).pow(2).mean(dim=1)
        self._step(self.opt_critic, self.critic, critic_loss)

        # actor i: replace its own action by a Gumbel-softmax sample and ascend Q_i (Lowe et al. 2017)
        logits = self.actor(obs)
        soft = _hard_gumbel_softmax(logits, self.noise)
        mine = torch.eye(n).repeat(s, 1).view(k, 1, n, 1)  # which slot of the joint action is truck i's
        joint = all_act.view(k, m, n, a) * (1 - mine) + per_swarm(soft).view(k, m, n, a) * mine
        actor_loss = -self.critic(torch.cat([all_obs, joint.flatten(-2)], -1)).squeeze(-1).mean(dim=1)
        actor_loss = actor_loss + 1e-3 * logits.pow(2).mean(dim=(1, 2))
        self.opt_critic.zero_grad(set_to_none=True)
        self._step(self.opt_actor, self.actor, actor_loss)
        return {"critic_loss": critic_loss, "actor_loss": actor_loss}

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        out = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "noise": [g.get_state() for g in self.noise],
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
        for g, saved in zip(self.noise, state["noise"], strict=True):
            g.set_state(saved)
        self.updates = state["updates"]
        if self.partner is not None and self.opt_partner is not None:
            self.partner.load_state_dict(state["partner"])
            self.opt_partner.load_state_dict(state["opt_partner"])
