"""Atomic output files: write under a temporary name in the same folder, then rename.

A failed or interrupted write never leaves a partial file at the destination, and
an existing destination is replaced only when asked.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from evvpr.errors import DestinationExistsError

__all__ = ["atomic_output", "temporary_sibling", "commit", "refuse_existing"]


def refuse_existing(path: str | os.PathLike[str], overwrite: bool) -> Path:
    """``path`` as a :class:`Path`; raises :class:`DestinationExistsError` if it exists
    and ``overwrite`` is false, and :class:`FileNotFoundError` if its folder is missing."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise DestinationExistsError("exists; pass overwrite=True (CLI: --overwrite) to replace it", path=path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path.parent}: output folder does not exist")
    return path


def temporary_sibling(path: Path) -> Path:
    """A new empty file next to ``path`` (private until :func:`commit`)."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    return Path(name)


def commit(tmp: Path, dst: Path, *, overwrite: bool) -> None:
    """Move the finished ``tmp`` to ``dst`` atomically (``tmp`` is gone afterwards).

    Without ``overwrite`` a ``dst`` that appeared in the meantime is never clobbered.
    The file gets the permissions of an ordinary new file (``0o666`` less the umask),
    whatever the writer created it with.
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    if overwrite:
        os.replace(tmp, dst)
        return
    try:
        os.link(tmp, dst)  # fails if dst exists
    except FileExistsError:
        tmp.unlink(missing_ok=True)
        raise DestinationExistsError("exists; pass overwrite=True (CLI: --overwrite) to replace it", path=dst) from None
    except OSError:  # file systems without hard links
        if dst.exists():
            tmp.unlink(missing_ok=True)
            raise DestinationExistsError("exists; pass overwrite=True (CLI: --overwrite) to replace it", path=dst) from None
        os.replace(tmp, dst)
        return
    tmp.unlink()


@contextmanager
def atomic_output(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; on success it becomes ``path``.

    Raises :class:`DestinationExistsError` before anything is written if ``path``
    exists and ``overwrite`` is false. On any exception the temporary file is removed
    and ``path`` is left as it was.
    """
    dst = refuse_existing(path, overwrite)
    tmp = temporary_sibling(dst)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    commit(tmp, dst, overwrite=overwrite)
