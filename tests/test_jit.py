"""Kernels compiled on first call: importing evvpr leaves numba out; a kernel equals its Python body."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from evvpr.jit import njit


def test_importing_the_cli_and_the_kernel_modules_does_not_import_numba():
    code = ("import sys, evvpr.cli, evvpr.represent, evvpr.denoise, evvpr.io.text, evvpr.io.prophesee; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _running_sum(values, out):
    total = 0.0
    for i in range(values.size):
        total += values[i]
        out[i] = total
    return total


def test_a_kernel_compiles_on_first_call_and_matches_its_python_body():
    kernel = njit(boundscheck=False)(_running_sum)
    assert kernel.py_func is _running_sum and kernel.__name__ == "_running_sum"
    values = np.random.default_rng(0).random(100)
    got, want = np.empty(100), np.empty(100)
    assert kernel(values, got) == _running_sum(values, want)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(got, np.cumsum(values))
    assert kernel(values[:3], got) == _running_sum(values[:3], want)  # the compiled dispatcher again
