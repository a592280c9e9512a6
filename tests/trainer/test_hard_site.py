"""Three trucks learn to beat the greedy dispatcher on a small pit where queueing at the near excavator is the rule."""

from __future__ import annotations

from pathlib import Path

from onboard.contract.site import load_site
from trainer.baselines.dispatch import greedy_policy
from trainer.config import load_config
from trainer.env.task import TaskConfig
from trainer.rollout import run_episodes
from trainer.train import SwarmTrainer

PIT = str(Path(__file__).parent / "sites" / "queue-pit-3.yaml")


def test_three_trucks_beat_the_greedy_dispatcher_on_a_queueing_pit(tmp_path: Path) -> None:
    greedy = int(run_episodes(TaskConfig(site=PIT), greedy_policy(load_site(PIT)))[0])
    assert greedy == 41  # every truck to the near excavator (the exact optimum is 32 steps)
    # the default setup and budget (2.25x the two-truck budget at three trucks), the first two seeds
    cfg = load_config("maximum-fee0", site=PIT, checkpoint_every=100_000)
    results = SwarmTrainer(cfg, [0, 1], tmp_path / "run", quiet=True).run()
    assert all(s["finished"] for s in results["swarms"]), results["swarms"]
    steps = [s["test_steps"] for s in results["swarms"]]
    assert max(steps) <= 0.9 * greedy, steps  # both swarms need at least 10 % fewer steps than the rule
