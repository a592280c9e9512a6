"""Train N independent swarms at once: one batched environment, one batched learner.

Swarm ``s`` owns environments ``s*E .. s*E+E-1`` of one :class:`VectorEnv` and
networks ``s*N .. s*N+N-1`` of the :class:`Learner`; nothing crosses between
swarms, so 64 swarms are 64 independent runs that share kernel launches. A
swarm's run depends on its seed and the config alone, bit for bit: its
episodes' starts, its exploration and its replay samples come from generators
seeded from its own seed (:class:`SwarmStreams`), its networks from its own
torch generators, every loss is a sum of per-network terms and the clipping is
per network; a batched matrix multiply gives each network's slice the bits it
gives alone (tests/trainer/test_reproducible.py trains a swarm alone, beside
others and on Dask, and compares).

A run directory holds ``run.json`` (config, seeds, site hash, versions),
``metrics.csv`` (one row per swarm per test evaluation), ``checkpoint.pt``
(everything needed to resume, written atomically) and, at the end,
``results.json`` (the final test of every swarm).
"""

from __future__ import annotations

import csv
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from onboard.contract.site import load_site
from onboard.errors import CoophaulError
from trainer import checkpoint
from trainer.config import TrainConfig
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv
from trainer.maddpg import Learner
from trainer.replay import Replay
from trainer.rollout import RANDOM_STARTS_SEED, random_start_states, run_episodes

METRIC_FIELDS = [
    "env_steps", "swarm", "seed", "episodes", "learning_score", "test_finished", "test_steps", "test_score",
    "random_start_finish_rate", "eps", "critic_loss", "partner_loss", "actor_loss", "steps_per_s",
]


@dataclass
class TestResult:
    steps: np.ndarray  # (S,) fixed-start test steps, -1 = did not finish in the limit
    random_finish: np.ndarray  # (S,) finish rate over the random starts (nan if none)
    random_steps: np.ndarray  # (S,) mean steps of the finished random-start episodes (nan if none)

    def validation(self) -> np.ndarray:
        """(S, 2) keys, larger is better: finish rate, then minus mean steps."""
        return np.stack([np.nan_to_num(self.random_finish, nan=-1.0),
                         -np.nan_to_num(self.random_steps, nan=1e9)], axis=1)


def test_swarms(learner: Learner, cfg: TrainConfig, random_starts: int = 0,
                seed: int = RANDOM_STARTS_SEED) -> TestResult:
    """The test task for every swarm: greedy actions, 200-step limit, fixed start (+ random starts, the same
    ``random_starts`` for every swarm: :func:`trainer.rollout.random_start_states`)."""
    s = learner.s
    task = TaskConfig(site=cfg.site, mode="test", fee=cfg.fee, step_cost=cfg.step_cost)
    def policy(obs: np.ndarray) -> np.ndarray:
        return learner.act(obs, 0.0, None, greedy=True)

    fixed = run_episodes(task, policy, batch=s, seed=seed)
    if random_starts == 0:
        return TestResult(fixed, np.full(s, np.nan), np.full(s, np.nan))
    per = random_starts  # environment b = swarm * per + start: every swarm from the same starts
    starts = random_start_states(task, per, seed).take(np.tile(np.arange(per), s))
    steps = run_episodes(task.with_overrides(start="random"), policy, batch=s * per, start=starts)
    per_swarm = steps.reshape(s, per).astype(np.float64)
    done = per_swarm >= 0
    with np.errstate(invalid="ignore"):
        mean_steps = np.where(done, per_swarm, 0).sum(axis=1) / done.sum(axis=1)
    return TestResult(fixed, done.mean(axis=1), mean_steps)


@dataclass
class Progress:
    """What the live display and the metrics file show."""

    env_steps: int = 0
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    learning_scores: list[list[int]] = field(default_factory=list)
    last_losses: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (S,), each swarm's own


class SwarmStreams:
    """One swarm's random streams, all spawned from its seed alone: episode starts, exploration, replay."""

    def __init__(self, seed: int, task: TaskConfig, envs: int, site: object) -> None:
        env_ss, act_ss, replay_ss = np.random.SeedSequence(seed).spawn(3)
        # the swarm's own environments, used only to draw its episodes' starts
        self.starts = VectorEnv(task, envs, site=site, seed=int(env_ss.generate_state(1)[0]))  # type: ignore[arg-type]
        self.act = np.random.default_rng(act_ss)
        self.replay = np.random.default_rng(replay_ss)

    def state(self) -> dict:
        return {"starts": self.starts._rng.bit_generator.state, "act": self.act.bit_generator.state,
                "replay": self.replay.bit_generator.state}

    def restore(self, state: dict) -> None:
        self.starts._rng.bit_generator.state = state["starts"]
        self.act.bit_generator.state = state["act"]
        self.replay.bit_generator.state = state["replay"]


@contextmanager
def deferred_interrupt() -> Iterator[Callable[[], bool]]:
    """Hold SIGINT and SIGTERM until the caller asks (``interrupted()``) at a point where its state is whole; a
    second signal interrupts at once. Outside the main thread (a Dask worker) signals are left alone."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    caught: list[int] = []

    def hold(signum: int, _frame: object) -> None:
        if caught:
            raise KeyboardInterrupt
        caught.append(signum)

    previous = {sig: signal.signal(sig, hold) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: bool(caught)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class SwarmTrainer:
    def __init__(self, cfg: TrainConfig, seeds: list[int], out: Path, quiet: bool = False,
                 tensorboard: Path | None = None) -> None:
        self.cfg, self.seeds, self.out, self.quiet = cfg, seeds, Path(out), quiet
        self.tb = None
        if tensorboard is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise CoophaulError("--tensorboard: needs the tensorboard package (pip install tensorboard)") from None
            self.tb = SummaryWriter(str(tensorboard))
        torch.set_num_threads(cfg.threads)
        self.site = load_site(cfg.site)
        s, e = len(seeds), cfg.envs_per_swarm
        self.s, self.e = s, e
        task = TaskConfig(site=cfg.site, mode="learn", fee=cfg.fee, step_cost=cfg.step_cost, start=cfg.start)
        self.streams = [SwarmStreams(seed, task, e, self.site) for seed in seeds]
        self.env = VectorEnv(task, s * e, site=self.site, seed=0)  # restarted here, each swarm from its own stream
        for sw, st in enumerate(self.streams):
            self.env.state.put(np.arange(sw * e, (sw + 1) * e), st.starts.state)
        self.obs = self.env.observe()
        self.n = self.env.n_trucks
        self.learner = Learner(cfg, s, self.n, self.env.obs_dim, self.env.n_actions, seeds)
        scale = cfg.budget_factor(self.n)  # the budget for this site's trucks (TrainConfig.budget_scale)
        self.env_steps, buffer_size = round(cfg.env_steps * scale), round(cfg.buffer_size * scale)
        self.replay = Replay(s, e, self.n, max(buffer_size // e, cfg.n_step + 1), self.env.n_cells,
                             self.env.task.target_loads)
        self.iterations = max(1, self.env_steps // e)
        self.it = 0
        self.update_credit = 0.0
        self.progress = Progress(episodes=np.zeros(s, dtype=np.int64), learning_scores=[[] for _ in range(s)])
        self.metrics: list[dict] = []
        self.best_key = np.full((s, 2), -np.inf)  # validation keys of the kept actors
        self.best_actor = [t.detach().clone() for t in self.learner.actor.parameters()]
        self.header = {
            "config_digest": cfg.digest(),
            "site_sha256": self.site.sha256,
            "seeds": list(seeds),
        }

    # ------------------------------------------------------------- checkpoint
    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def save(self) -> None:
        payload = {
            "it": self.it,
            "update_credit": self.update_credit,
            "learner": self.learner.state_dict(),
            "replay": self.replay.state_dict(),
            "env_state": self.env.clone_state(),
            "streams": [st.state() for st in self.streams],
            "obs": self.obs,
            "progress": self.progress,
            "metrics": self.metrics,
            "best_key": self.best_key,
            "best_actor": self.best_actor,
        }
        checkpoint.save(self.checkpoint_path, self.header, payload)

    def resume(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        _, p = checkpoint.load(self.checkpoint_path, expect=self.header)
        self.it, self.update_credit = p["it"], p["update_credit"]
        self.learner.load_state_dict(p["learner"])
        self.replay.load_state_dict(p["replay"])
        self.env.restore_state(p["env_state"])
        for st, saved in zip(self.streams, p["streams"], strict=True):
            st.restore(saved)
        self.obs, self.progress, self.metrics = p["obs"], p["progress"], p["metrics"]
        self.best_key, self.best_actor = p["best_key"], p["best_actor"]
        return True

    # ------------------------------------------------------------- loop
    def epsilon(self, it: int) -> float:
        cfg = self.cfg
        frac = min(1.0, it / max(1.0, cfg.eps_decay * self.iterations))
        return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)

    def _eps_per_env(self) -> np.ndarray:
        eps = self.epsilon(self.it)
        e = self.e
        ladder = 1.0 + self.cfg.eps_ladder * np.arange(e) / max(1, e - 1)
        return np.tile(eps**ladder, self.s)  # env b = swarm * E + e

    def _collect(self) -> None:
        before = self.env.clone_state()
        actions = self.learner.act(self.obs, self._eps_per_env(), [st.act for st in self.streams])
        self.obs, rew, term, trunc, info = self.env.step(actions)
        self.replay.add(before, actions, rew, term, trunc, self.env.state)  # copied in: the state reached
        done = np.flatnonzero(term | trunc)
        self._restart(done)
        # a swarm's fixed-start environments: all, or with mixed starts its even ones (TaskConfig.start)
        local = done % self.e
        fixed = done if self.cfg.start == "fixed" else done[local % 2 == 0] if self.cfg.start == "mixed" else done[:0]
        limit = self.env.step_limit
        for b in fixed:
            sw = b // self.e
            self.progress.episodes[sw] += 1
            steps = int(info["steps"][b])
            self.progress.learning_scores[sw].append(limit - steps if term[b] else 0)  # eq. 12

    def _restart(self, done: np.ndarray) -> None:
        """Fresh episodes in the environments ``done``, each swarm's drawn from its own stream."""
        for sw in np.unique(done // self.e):
            index = done[done // self.e == sw]
            local = index - sw * self.e
            starts = self.streams[sw].starts
            self.obs[:, index] = starts.reset_envs(local)
            self.env.state.put(index, starts.state.take(local))

    def _learn(self) -> None:
        cfg = self.cfg
        if len(self.replay) < max(cfg.learning_starts, cfg.batch_size):
            return
        self.update_credit += cfg.updates_per_step
        self.learner.set_lr_scale(1.0 - (1.0 - cfg.lr_final) * self.it / self.iterations)
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            batch = self.replay.sample(cfg.batch_size, cfg.gamma, cfg.n_step, [st.replay for st in self.streams])
            self.progress.last_losses = self.learner.update(batch)

    def _evaluate(self, steps_per_s: float) -> TestResult:
        res = test_swarms(self.learner, self.cfg, self.cfg.eval_random_starts)
        self._keep_best(res.validation())
        env_steps = (self.it + 1) * self.e
        for sw in range(self.s):
            ls = self.progress.learning_scores[sw]
            finished = bool(res.steps[sw] >= 0)
            self.metrics.append({
                "env_steps": env_steps,
                "swarm": sw,
                "seed": self.seeds[sw],
                "episodes": int(self.progress.episodes[sw]),
                "learning_score": float(np.mean(ls[-5:])) if ls else "",
                "test_finished": int(finished),
                "test_steps": int(res.steps[sw]) if finished else "",
                "test_score": 200 - int(res.steps[sw]) if finished else "",
                "random_start_finish_rate": "" if np.isnan(res.random_finish[sw]) else float(res.random_finish[sw]),
                "eps": round(self.epsilon(self.it), 4),
                **{k: round(float(v[sw]), 6) for k, v in self.progress.last_losses.items() if k in METRIC_FIELDS},
                "steps_per_s": round(steps_per_s, 1),
            })
        if self.tb is not None:
            fin = res.steps >= 0
            self.tb.add_scalar("test/finish_rate", float(fin.mean()), env_steps)
            if fin.any():
                self.tb.add_scalar("test/median_score", float(200 - np.median(res.steps[fin])), env_steps)
            self.tb.add_scalar("validation/finish_rate", float(np.nanmean(res.random_finish)), env_steps)
            for k, v in self.progress.last_losses.items():
                self.tb.add_scalar(f"loss/{k}", float(np.mean(v)), env_steps)
        return res

    def _keep_best(self, key: np.ndarray) -> None:
        """Snapshot the actors of every swarm whose validation is at least as good as its best so far."""
        finish, steps = self.best_key[:, 0], self.best_key[:, 1]
        better = (key[:, 0] > finish) | ((key[:, 0] == finish) & (key[:, 1] >= steps))
        if not better.any():
            return
        self.best_key[better] = key[better]
        nets = torch.from_numpy(np.repeat(better, self.n))  # network k = swarm * N + truck
        with torch.no_grad():
            for kept, live in zip(self.best_actor, self.learner.actor.parameters(), strict=True):
                kept[nets] = live[nets]

    def write_metrics(self) -> None:
        with open(self.out / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, restval="")
            w.writeheader()
            w.writerows(self.metrics)

    def run(self, resume: bool = False, stop_after: int | None = None) -> dict:
        """Train to the budget (or ``stop_after`` iterations, for tests); returns the final results."""
        self.out.mkdir(parents=True, exist_ok=True)
        resumed = resume and self.resume()
        (self.out / "run.json").write_text(json.dumps({
            "config": self.cfg.model_dump(),
            "seeds": self.seeds,
            "site": self.site.name,
            "site_sha256": self.site.sha256,
            "config_digest": self.cfg.digest(),
            "code_version": checkpoint.CODE_VERSION,
            "trucks": self.n,
            "env_steps": self.env_steps,  # the budget per swarm, budget_scale applied
            "obs_dim": self.env.obs_dim,
            "n_actions": self.env.n_actions,
        }, indent=2))
        eval_every = max(1, self.cfg.eval_every // self.e)
        ckpt_every = max(1, self.cfg.checkpoint_every // self.e)
        from trainer.progress import TrainDisplay

        display = TrainDisplay(self.iterations, self.s, quiet=self.quiet, start=self.it)
        t0, it0 = time.perf_counter(), self.it
        last = None
        with display, deferred_interrupt() as interrupted:
            while self.it < self.iterations:
                self._collect()
                self._learn()
                rate = (self.it + 1 - it0) * self.e * self.s / max(time.perf_counter() - t0, 1e-9)
                if (self.it + 1) % eval_every == 0 or self.it + 1 == self.iterations:
                    last = self._evaluate(rate)
                    self.write_metrics()
                    display.update(self.it + 1, self.progress, last, rate)
                elif (self.it + 1) % 50 == 0:
                    display.update(self.it + 1, self.progress, last, rate)
                self.it += 1
                if self.it % ckpt_every == 0 or self.it == self.iterations or interrupted():
                    self.save()
                if interrupted():
                    print(f"coophaul train: stopped at {self.it * self.e:,} of {self.iterations * self.e:,} env "
                          f"steps per swarm; checkpoint in {self.checkpoint_path} (--resume continues)",
                          file=sys.stderr, flush=True)
                    raise KeyboardInterrupt
                if stop_after is not None and self.it - it0 >= stop_after:
                    return {"stopped_at": self.it, "resumed": resumed}
        torch.save({"actor": self.learner.actor.state_dict(), "header": self.header}, self.out / "actors_last.pt")
        if self.cfg.keep == "best-validation" and np.isfinite(self.best_key[:, 0]).all():
            with torch.no_grad():
                for kept, live in zip(self.best_actor, self.learner.actor.parameters(), strict=True):
                    live.copy_(kept)
        final = test_swarms(self.learner, self.cfg, self.cfg.eval_random_starts)
        results = self.results(final)
        (self.out / "results.json").write_text(json.dumps(results, indent=2))
        torch.save({"actor": self.learner.actor.state_dict(), "header": self.header}, self.out / "actors.pt")
        return results

    def results(self, res: TestResult) -> dict:
        swarms = []
        for sw in range(self.s):
            fin = bool(res.steps[sw] >= 0)
            swarms.append({
                "seed": self.seeds[sw],
                "finished": fin,
                "test_steps": int(res.steps[sw]) if fin else None,
                "test_score": 200 - int(res.steps[sw]) if fin else None,
                "random_start_finish_rate": None if np.isnan(res.random_finish[sw]) else float(res.random_finish[sw]),
            })
        return {
            "site": self.site.name,
            "config": self.cfg.model_dump(),
            "swarms": swarms,
            "finish_rate": float(np.mean([s["finished"] for s in swarms])),
        }
