"""Preloaded into the worker processes of facecloud's local Dask cluster (``preload``).

A Ctrl-C on the terminal reaches every process of its group, the workers too; it is the
driver's to handle (it cancels the jobs and closes the cluster), so a worker ignores it
instead of dying with a KeyboardInterrupt traceback on stderr.
"""

from __future__ import annotations

import signal
from typing import Any


def dask_setup(worker: Any) -> None:
    """Called by Dask in the worker process when the worker starts (its main thread): SIGINT is
    ignored from then on. ``worker``: the ``distributed.Worker`` (unused).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
