"""One exception family for everything facecloud refuses.

The CLI turns any :class:`FaceCloudError` into one line on stderr and exit
code 2. Messages name the file (when there is one), the field and what was
expected, so the line is enough to fix the input.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Sequence
from os import PathLike
from typing import Any


class FaceCloudError(Exception):
    """Base class of every error facecloud raises on purpose."""


class InputError(FaceCloudError, ValueError):
    """Bad input: a file or array that is not what was expected.

    ``path`` (when given) is prefixed to the message: ``"scan.ply: ..."``.
    """

    def __init__(self, message: str, path: str | PathLike[str] | None = None):
        self.path = None if path is None else str(path)
        self.reason = message
        super().__init__(message if path is None else f"{path}: {message}")


class FormatError(InputError):
    """A file whose content does not match its format (truncated, corrupt, lying header)."""


class DegenerateError(FaceCloudError):
    """Geometry that does not determine the answer (too few points, a plane for ICP, ...)."""


class OutputError(FaceCloudError):
    """An output that cannot be written: an unwritable or missing folder, a path that is a
    directory, a folder holding an earlier run, an image too large to allocate.

    Raised before any work starts where the command line can tell (``path``
    prefixed to the message as for :class:`InputError`).
    """

    def __init__(self, message: str, path: str | PathLike[str] | None = None):
        self.path = None if path is None else str(path)
        self.reason = message
        super().__init__(message if path is None else f"{path}: {message}")


class AlignmentError(FaceCloudError):
    """A global face motion (registration, paper eq. 1) too poor to build on.

    ``result`` is the :class:`~facecloud.registration.RegistrationResult`
    (its ``fitness``, ``inlier_rmse`` and ``spacing`` say how poor); the
    message names the keyframes and the thresholds that were missed.
    """

    def __init__(self, message: str, result: object = None):
        self.result = result
        super().__init__(message)


def about(exc: FaceCloudError, what: str) -> FaceCloudError:
    """A copy of ``exc`` (same class and attributes) whose message starts ``"<what>: "``: for
    an error of one input raised where only the caller knows which input it was."""
    new = copy.copy(exc)
    new.args = (f"{what}: {exc}",)
    return new


def name_keyframes(exc: FaceCloudError, names: Sequence[str | PathLike[str]]) -> FaceCloudError:
    """An error of "keyframe i", "keyframes i and j" (or "source and target") naming the
    files ``names[i]`` instead (same class and attributes); any other error as it is."""
    text = str(exc)
    m = re.match(r"keyframes (\d+) and (\d+): ", text)
    one = re.match(r"keyframe (\d+): ", text)
    if m:
        text = f"{names[int(m[1])]} and {names[int(m[2])]}: " + text[m.end() :]
    elif one:
        text = f"{names[int(one[1])]}: " + text[one.end() :]
    elif text.startswith("source and target: "):
        text = f"{names[0]} and {names[1]}: " + text[len("source and target: ") :]
    else:
        return exc
    named = copy.copy(exc)
    named.args = (text,)
    return named


def optional_import(module: str, extra: str) -> Any:
    """Import an optional dependency when a feature needs it.

    Parameters
    ----------
    module : str
        The module to import, e.g. ``"imageio_ffmpeg"``.
    extra : str
        What to install for it, named in the message, e.g. ``"facecloud[render]"``.

    Returns
    -------
    module
        The imported module.

    Raises
    ------
    FaceCloudError
        ``module`` is not installed: "this needs the optional package 'module': pip install
        'extra'" (the CLI's one line, exit code 2).
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise FaceCloudError(
            f"this needs the optional package {module!r}: pip install '{extra}'"
        ) from exc
