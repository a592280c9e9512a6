"""The live training display: episode, learning score, test score, steps/s (rich, on stderr), in 80 columns."""

from __future__ import annotations

from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

if TYPE_CHECKING:
    from trainer.train import Progress as TrainProgress
    from trainer.train import TestResult


class TrainDisplay:
    """One line: ``train [bar] 42% ep 12 learn 9876 test 130 88% 12.3k/s 0:00:41 0:00:57``.

    The status is at most 41 characters (``status``), so the whole line fits an 80-column terminal.
    """

    def __init__(self, iterations: int, swarms: int, quiet: bool = False, start: int = 0,
                 console: Console | None = None) -> None:
        self.quiet = quiet
        self.swarms = swarms
        self._bar = Progress(
            TextColumn("[bold]train[/]"),
            BarColumn(bar_width=10),
            TextColumn("{task.percentage:>3.0f}%"),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console or Console(stderr=True),
            disable=quiet,
            refresh_per_second=4,
        )
        self._task = self._bar.add_task("train", total=iterations, completed=start, status="")

    def __enter__(self) -> TrainDisplay:
        self._bar.__enter__()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self._bar.__exit__(et, ev, tb)

    @staticmethod
    def status(progress: TrainProgress, test: TestResult | None, rate: float) -> str:
        """Median episodes and learning score over the swarms, the last test's median score and finish rate
        (``-`` before the first test), and environment steps per second of all swarms together."""
        episodes = int(np.median(progress.episodes)) if progress.episodes.size else 0
        recent = [s[-1] for s in progress.learning_scores if s]
        learn = f"{np.median(recent):.0f}" if recent else "-"
        if test is not None:
            fin = test.steps >= 0
            score = f"{200 - np.median(test.steps[fin]):.0f}" if fin.any() else "-"
            test_txt = f"test {score} {fin.mean():.0%}"
        else:
            test_txt = "test -"
        speed = f"{rate / 1000:.1f}k/s" if rate < 99_950 else f"{rate / 1e6:.2f}M/s"
        ep = f"{episodes}" if episodes < 100_000 else f"{episodes // 1000}k"
        return f"ep {ep} learn {learn} {test_txt} {speed}"

    def update(self, it: int, progress: TrainProgress, test: TestResult | None, rate: float) -> None:
        self._bar.update(self._task, completed=it, status=self.status(progress, test, rate))
