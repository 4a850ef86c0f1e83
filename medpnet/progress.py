"""Progress bars for long commands: Rich on a terminal, silent when piped, in CI, or with --quiet.

Library code (registration/, storage/, bench/) never imports this: it takes an optional
`progress: Callable[[int], None]` that advances by n, and the CLI passes `bar.advance` in.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")


def enabled(quiet: bool = False) -> bool:
    """Bars only on an interactive terminal and never under --quiet."""
    return not quiet and sys.stderr.isatty()


@contextmanager
def bar(description: str, total: int | None, quiet: bool = False) -> Iterator[Callable[[int], None]]:
    """Yield `advance(n=1)`; draws a bar on stderr when enabled, else does nothing."""
    if not enabled(quiet):
        yield lambda n=1: None
        return
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, transient=False) as p:
        task = p.add_task(description, total=total)
        yield lambda n=1: p.advance(task, n)


def track(items: Iterable[T], description: str, total: int | None = None, quiet: bool = False) -> Iterator[T]:
    """Iterate with a bar (see `bar`)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with bar(description, total, quiet) as advance:
        for item in items:
            yield item
            advance(1)
