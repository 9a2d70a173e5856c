"""Progress bars (rich) for every step longer than a second, and step timing."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import (BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)


class Steps:
    """Times named steps and shows a progress bar for each.

    ``with steps.step("sky visibility", total=n) as advance: advance(k)``.
    Bars are drawn only when ``enabled`` (and stderr is a terminal, or
    ``force_terminal``); timings are always kept in ``seconds``.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.seconds: dict[str, float] = {}

    @contextmanager
    def step(self, name: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        t0 = time.perf_counter()
        if not self.enabled:
            yield lambda n=1: None
        else:
            columns = [TextColumn("{task.description:<28}"), BarColumn(), TaskProgressColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn()]
            with Progress(*columns, transient=False, console=_console()) as bar:
                task = bar.add_task(name, total=total if total else 1)
                yield lambda n=1: bar.advance(task, n)
                if not total:
                    bar.update(task, completed=1)
                else:
                    bar.update(task, completed=total)
        self.seconds[name] = round(self.seconds.get(name, 0.0) + time.perf_counter() - t0, 4)


_CONSOLE = None


def _console():
    global _CONSOLE
    if _CONSOLE is None:
        _CONSOLE = Console(file=sys.stderr)
    return _CONSOLE
