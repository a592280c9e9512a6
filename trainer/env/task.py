"""The task configuration: which site, how it is scored and rewarded."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from onboard.contract.site import Site, Task, load_site
from onboard.errors import CoophaulError


@dataclass(frozen=True)
class TaskConfig:
    """How an episode on a site is run and rewarded.

    Fields left ``None`` take the site map's ``task`` section.
    """

    site: str = "default"
    """Shipped site name (``default``, ``three-trucks``, ``two-bottlenecks``) or a YAML path."""
    mode: Literal["test", "learn"] = "test"
    """``test``: the step limit is ``test_step_limit`` (200); ``learn``: ``learn_step_limit`` (10000)."""
    target_loads: int | None = None
    """Loads to deliver to the fill area before the episode ends."""
    load_steps: int | None = None
    """Steps the excavator takes to load one truck."""
    dump_steps: int | None = None
    """Steps a truck takes to dump at the fill area."""
    step_limit: int | None = None
    """Overrides the step limit that ``mode`` picks."""
    reward_load: float = 1.0
    """Direct reward to a truck when the excavator finishes loading it."""
    reward_dump: float = 1.0
    """Direct reward to a truck when it finishes dumping a load."""
    step_cost: float = 0.01
    """Time cost every truck pays each step."""
    fee: float = 0.0
    """Cooperation fee delta in [0, 1] (study eq. 11): each other truck receives r_direct * fee."""
    start: Literal["fixed", "random", "mixed"] = "fixed"
    """``fixed``: trucks start at the site's start nodes, empty; ``random``: at seeded random cells
    (not on a single-lane road, not in service), each loaded with probability 1/2; ``mixed``: the odd
    environments of a batch start random, the even ones fixed."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.fee <= 1.0:
            raise CoophaulError(f"fee: must be in [0, 1], got {self.fee}")
        if self.mode not in ("test", "learn"):
            raise CoophaulError(f"mode: must be test or learn, got {self.mode!r}")
        if self.start not in ("fixed", "random", "mixed"):
            raise CoophaulError(f"start: must be fixed, random or mixed, got {self.start!r}")
        for name in ("target_loads", "load_steps", "dump_steps", "step_limit"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise CoophaulError(f"{name}: must be an integer >= 1, got {value!r}")

    def with_overrides(self, **overrides: Any) -> TaskConfig:
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise CoophaulError(f"{bad[0]}: not a task option (options: {', '.join(sorted(names))})")
        return dataclasses.replace(self, **overrides)

    def resolve(self, site: Site | None = None) -> tuple[Site, Task, int]:
        """The site, its task with this config's overrides, and the step limit."""
        site = site or load_site(self.site)
        t = site.task
        task = Task(
            target_loads=self.target_loads or t.target_loads,
            load_steps=self.load_steps or t.load_steps,
            dump_steps=self.dump_steps or t.dump_steps,
            test_step_limit=t.test_step_limit,
            learn_step_limit=t.learn_step_limit,
        )
        limit = self.step_limit or (task.test_step_limit if self.mode == "test" else task.learn_step_limit)
        return site, task, limit
