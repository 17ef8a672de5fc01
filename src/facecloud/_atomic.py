"""Atomic file output: write to a temporary file beside the target, then rename.

An interrupted run leaves either the old file or no file, never a half-written
one that looks complete.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Literal


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Context manager: a temporary path next to ``path``, renamed onto ``path`` on success.

    Parameters
    ----------
    path : path
        The file to write (its folder is created). The temporary name
        ``.<stem>.XXXX.part<suffix>`` keeps the suffix, so that format sniffing by extension
        works (for writers that insist on a file name: imageio, plyfile, ...).

    Yields
    ------
    Path
        The temporary file to write; on an exception it is removed and ``path`` is left as
        it was. An ``OSError`` that names no file (a full disk) is given ``path`` as its
        ``filename``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp_path, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)  # a full disk's write() names no file: say which
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: Literal["w", "wb"] = "wb") -> Iterator[IO]:
    """Context manager: a temporary file open for writing, flushed, fsynced and renamed onto
    ``path`` when the block ends cleanly (:func:`atomic_path`).

    Parameters
    ----------
    path : path
    mode : {"w", "wb"}
        Text (UTF-8) or binary.

    Yields
    ------
    file object
    """
    with atomic_path(path) as tmp:
        encoding = None if "b" in mode else "utf-8"
        with open(tmp, mode, encoding=encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
