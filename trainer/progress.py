"""The live training display: episode, learning score, test score, steps/s (rich, on stderr)."""

from __future__ import annotations

from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

if TYPE_CHECKING:
    from trainer.train import Progress as TrainProgress
    from trainer.train import TestResult


class TrainDisplay:
    def __init__(self, iterations: int, swarms: int, quiet: bool = False, start: int = 0) -> None:
        self.quiet = quiet
        self.swarms = swarms
        self._bar = Progress(
            TextColumn("[bold]train[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            disable=quiet,
            refresh_per_second=4,
        )
        self._task = self._bar.add_task("train", total=iterations, completed=start, status="")

    def __enter__(self) -> TrainDisplay:
        self._bar.__enter__()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self._bar.__exit__(et, ev, tb)

    def update(self, it: int, progress: TrainProgress, test: TestResult | None, rate: float) -> None:
        episodes = int(np.median(progress.episodes)) if progress.episodes.size else 0
        recent = [s[-1] for s in progress.learning_scores if s]
        learn = f"{np.median(recent):.0f}" if recent else "-"
        if test is not None:
            fin = test.steps >= 0
            score = f"{200 - np.median(test.steps[fin]):.0f}" if fin.any() else "-"
            test_txt = f"test score {score} ({fin.mean():.0%} finish)"
        else:
            test_txt = "test -"
        status = f"ep {episodes}  learn score {learn}  {test_txt}  {rate:,.0f} steps/s"
        self._bar.update(self._task, completed=it, status=status)
