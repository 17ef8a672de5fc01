"""The one shape of progress bar the package shows: rich, on stderr, imported only when shown."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any


def progress_bar(
    first: str = "{task.description}",
    *,
    status: bool = False,
    eta_label: str = "left",
    transient: bool = True,
    console: Any = None,
) -> Any:
    """A ``rich.progress.Progress`` (not started): ``first`` column, bar, done / total, the
    task's ``status`` field when ``status``, elapsed, then ``eta_label`` and the time left
    only once there is an estimate (a known total and at least one step done; never the
    elapsed time in its place). ``console``: a rich Console (default a new one on stderr)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class TimeLeft(ProgressColumn):
        """``<eta_label> H:MM:SS`` from rich's estimate, or nothing while there is none."""

        remaining = TimeRemainingColumn()

        def render(self, task: Any) -> Text:
            if task.total is None or not task.completed or task.finished:
                return Text("")
            return Text(f"{eta_label} ") + self.remaining.render(task)

    columns = [TextColumn(first), BarColumn(), MofNCompleteColumn()]
    if status:
        columns.append(TextColumn("{task.fields[status]}"))
    columns += [TimeElapsedColumn(), TimeLeft()]
    return Progress(
        *columns, console=Console(stderr=True) if console is None else console, transient=transient
    )


def track(items: Sequence[Any], label: str, show: bool) -> Iterator[Any]:
    """``items`` in order, with a :func:`progress_bar` labelled ``label`` (done / total, elapsed,
    time left) while they are consumed, when ``show`` and stderr is a terminal."""
    if not show:
        yield from items
        return
    from rich.console import Console

    console = Console(stderr=True)
    if not console.is_terminal:  # no bar (and no stray blank lines) in logs and pipes
        yield from items
        return
    with progress_bar(console=console) as bar:
        yield from bar.track(items, total=len(items), description=label)
