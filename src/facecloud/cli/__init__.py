"""The ``facecloud`` command line.

Every command is a thin shell around a library function. Heavy imports happen
inside the commands so that ``facecloud --help`` is instant.

Promises, for every command:

* A :class:`~facecloud.errors.FaceCloudError` (and any error of the operating
  system: a full disk, a permission) becomes one line on stderr,
  ``facecloud: error: ...``, and exit code 2, never a traceback. A warning is
  one line, ``facecloud: warning: ...``.
* Outputs are checked before any work starts (:func:`check_out_file`,
  :func:`check_out_folder`): a path that is a folder (or, for a folder, a file),
  a folder that cannot be written, an image size beyond
  :data:`facecloud.render.camera.MAX_PIXELS` or a frame rate <= 0 stop the
  command at once. Missing parent folders are created, for every command,
  when the output is written; so a command that fails creates nothing.
* Files are written atomically; a morph folder is written into a temporary
  folder beside ``--out`` and swapped in at the end
  (:class:`~facecloud.io.outputs.FrameWriter`), so it never mixes two runs.

Exit codes: 0 done; 2 bad input, options or outputs (also click's usage
errors), or an unreliable alignment in ``match``/``morph`` (``--force`` goes
on); 3 ``align`` printed a result that did not converge or is not
satisfactory (``--force``: 0); 130 interrupted (Ctrl-C), 143 terminated
(SIGTERM): one line, and the temporary files and folders of the run removed.
"""

from __future__ import annotations

import os
import signal
import sys

import click

from facecloud.cli import images, motion, rig, scans, tools  # noqa: F401  (they register the commands)
from facecloud.cli._common import EXIT_ERROR, EXIT_UNRELIABLE, Stopped, app
from facecloud.errors import FaceCloudError

__all__ = ["EXIT_ERROR", "EXIT_UNRELIABLE", "app", "main"]


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command line: ``facecloud: warning: <message>``, one line."""
    text = " ".join(str(message).split())
    click.echo(f"facecloud: warning: {text}", err=True)


def main() -> None:
    """Entry point: run the app, turning facecloud's own errors into one line and exit code 2."""
    import warnings

    _one_blas_thread()
    warnings.showwarning = _one_line_warning
    signal.signal(signal.SIGTERM, _terminated)
    try:
        app.main(prog_name="facecloud")
    except FaceCloudError as exc:
        if getattr(exc, "problems", None):  # a manifest's problems: one line each
            lines = str(exc).splitlines()
            for line in lines[:-1]:
                click.echo(f"facecloud: error: {' '.join(line.split())}", err=True)
            _fail(lines[-1])
        _fail(str(exc))
    except OSError as exc:  # a full disk, a permission, a path that vanished: still one line
        where = f"{exc.filename}: " if exc.filename else ""
        _fail(f"{where}{exc.strerror or exc}")
    except MemoryError:
        _fail("out of memory (a smaller --width/--height, fewer points or frames may fit)")
    except (KeyboardInterrupt, Stopped) as exc:
        signum = exc.signum if isinstance(exc, Stopped) else signal.SIGINT
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        what = "terminated" if signum == signal.SIGTERM else "interrupted"
        click.echo(f"facecloud: {what}", err=True)
        sys.exit(128 + signum)


def _terminated(signum: int, _frame: object) -> None:
    """SIGTERM handler: unwind the run like Ctrl-C does (its temporary files are removed)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup
    raise Stopped(signum)


def _fail(message: str) -> None:
    click.echo(f"facecloud: error: {' '.join(message.split())}", err=True)
    sys.exit(EXIT_ERROR)


def _one_blas_thread() -> None:
    """Run numpy's BLAS on one thread in this process, unless the user chose otherwise.

    OpenBLAS starts a thread per core when numpy loads and spins them between
    calls; facecloud's matrix products are small ((n, 3) @ (3, 3), 6x6 solves)
    and its parallel work is its own (k-d tree workers, thread pools), which
    the spinning threads compete with: a 40k-point ``morph`` used 0.2-0.3 s
    more CPU with two BLAS threads, for the same wall time on an idle machine
    (BENCHMARK.md). Must run before numpy is imported (``import facecloud``
    does not import it).
    """
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
