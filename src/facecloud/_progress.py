"""The one shape of progress bar the package shows: rich, on stderr, imported only when shown."""

from __future__ import annotations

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
    task's ``status`` field when ``status``, elapsed, ``eta_label``, time left. ``console``:
    a rich Console (default a new one on stderr)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn(first), BarColumn(), MofNCompleteColumn()]
    if status:
        columns.append(TextColumn("{task.fields[status]}"))
    columns += [TimeElapsedColumn(), TextColumn(eta_label), TimeRemainingColumn()]
    return Progress(
        *columns, console=Console(stderr=True) if console is None else console, transient=transient
    )
