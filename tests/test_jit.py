"""Kernels compiled on first call: importing evvpr leaves numba out; a kernel equals its Python body.

numba is a dependency of evvpr (pyproject.toml), so these tests fail, not skip, without it.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np

from evvpr.jit import njit


def test_numba_is_installed():
    assert importlib.util.find_spec("numba") is not None, "numba is a dependency of evvpr; every kernel needs it"


def test_importing_the_cli_and_the_kernel_modules_does_not_import_numba_until_a_kernel_runs():
    code = ("import sys, numpy, evvpr.cli, evvpr.represent, evvpr.denoise, evvpr.io.text, evvpr.io.prophesee\n"
            "before = 'numba' in sys.modules\n"
            "from evvpr.events import Events, SensorSize\n"
            "events = Events.from_arrays([10, 20], [0, 1], [0, 1], [1, 0], SensorSize(2, 2))\n"
            "evvpr.represent.event_image(events, 15, dt_us=10)\n"
            "print(before, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]  # lazy, and the first kernel call imports numba


def _running_sum(values, out):
    total = 0.0
    for i in range(values.size):
        total += values[i]
        out[i] = total
    return total


def _square(n):
    return n * n


def test_a_kernel_compiles_on_first_call_and_matches_its_python_body():
    kernel = njit(boundscheck=False)(_running_sum)
    assert kernel.py_func is _running_sum and kernel.__name__ == "_running_sum"
    values = np.random.default_rng(0).random(100)
    got, want = np.empty(100), np.empty(100)
    assert kernel(values, got) == _running_sum(values, want)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(got, np.cumsum(values))
    assert kernel(values[:3], got) == _running_sum(values[:3], want)  # the compiled dispatcher again


def test_a_kernel_runs_compiled_not_as_python():
    # Compiled code multiplies 64-bit integers, which wrap; Python's integers do not: 2**80 = 2**16 * 2**64.
    assert _square(2**40) == 2**80
    assert njit(_square)(2**40) == 0
