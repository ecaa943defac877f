"""Process setup of the command line: BLAS runs on one thread.

tpgen's linear algebra is thousands of tiny products (3 × 3 to 12 × 12: a matrix
exponential per frozen plant loop, a Lyapunov check per lattice point). OpenBLAS's
threads cost far more than they give there and, on a loaded machine, spin against each
other: the plant check of ``examples/dc_servo.toml`` took 12 s with the default thread
pool on a 2-core machine at load 3, and 20 ms on one thread. The results do not depend
on it (``tests/test_golden_blas.py`` runs 1 and 2 threads).

The thread count is read when numpy loads its BLAS, so this module must be imported
before numpy: :mod:`tpgen.cli` imports it first. A variable the user set is kept.
A program that uses tpgen as a library sets ``OPENBLAS_NUM_THREADS=1`` itself.
"""

from __future__ import annotations

import os

__all__ = ["THREAD_VARIABLES"]

#: the variables OpenBLAS, OpenMP-built BLAS (and MKL) read at start-up
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

for _name in THREAD_VARIABLES:
    os.environ.setdefault(_name, "1")
