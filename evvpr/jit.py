"""Numba kernels compiled on their first call, so that importing evvpr never imports numba.

:func:`njit` stands in for ``numba.njit`` (with ``cache=True, nogil=True`` by default)
on kernels that call no other kernel. Importing numba costs about a second, which
every ``evvpr`` command would otherwise pay at start-up; with this decorator only the
commands that run a kernel pay it, once, when the first call compiles the kernel (or
loads it from numba's on-disk cache).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any


def njit(fn: Callable | None = None, /, **options: Any) -> Callable:
    """``fn`` compiled by ``numba.njit(**options)`` on its first call.

    Used bare (``@njit``) or with options (``@njit(boundscheck=False)``). The plain
    Python function stays available as ``kernel.py_func``, as on a numba dispatcher.
    """
    if fn is None:
        return functools.partial(njit, **options)
    options = {"cache": True, "nogil": True, **options}
    compiled = None

    @functools.wraps(fn)
    def kernel(*args):
        nonlocal compiled
        if compiled is None:
            import numba

            compiled = numba.njit(**options)(fn)
        return compiled(*args)

    kernel.py_func = fn
    return kernel
