"""Atomic output files: write under a temporary name in the same folder, then rename.

A failed or interrupted write never leaves a partial file at the destination, and
an existing destination is replaced only when asked.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from evvpr.errors import DestinationExistsError

__all__ = ["atomic_output", "atomic_folder", "temporary_sibling", "commit", "refuse_existing"]


def _umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask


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
    os.chmod(tmp, 0o666 & ~_umask())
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


@contextmanager
def atomic_folder(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a new temporary folder to fill; on success it becomes the folder ``path``.

    Raises :class:`DestinationExistsError` before anything is written if ``path``
    exists and ``overwrite`` is false. With ``overwrite`` an existing ``path`` is moved
    aside, replaced, then deleted. On any exception the temporary folder is removed
    and ``path`` is left as it was. The folder gets the permissions of an ordinary new
    folder (``0o777`` less the umask).
    """
    dst = refuse_existing(path, overwrite)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".part", dir=dst.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.chmod(tmp, 0o777 & ~_umask())
    if not (dst.exists() or dst.is_symlink()):
        os.replace(tmp, dst)
        return
    if not overwrite:  # appeared in the meantime: never clobbered
        shutil.rmtree(tmp, ignore_errors=True)
        raise DestinationExistsError("exists; pass overwrite=True (CLI: --overwrite) to replace it", path=dst)
    old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
    os.replace(dst, old)
    os.replace(tmp, dst)
    shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink(missing_ok=True)
