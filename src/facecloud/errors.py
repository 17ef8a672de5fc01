"""One exception family for everything facecloud refuses.

The CLI turns any :class:`FaceCloudError` into one line on stderr and exit
code 2. Messages name the file (when there is one), the field and what was
expected, so the line is enough to fix the input.
"""

from __future__ import annotations

from os import PathLike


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


class ConvergenceError(FaceCloudError):
    """An iterative method that did not reach a usable result."""
