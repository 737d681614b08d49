"""Telescale's middleware: the bus, the loop's pure logic, the roles and the ``telescale`` command."""

import os

# One BLAS thread per process, unless the user says otherwise; it must be set before numpy loads
# OpenBLAS. Our matrices are tiny (6×6 posteriors, 29-parameter prior fits, 3×3 rotations) and
# several processes share two cores: OpenBLAS's worker threads spin while they wait, and measured
# here under load an L-BFGS-B evaluation of the prior fit took 4.7 ms with 2 threads against
# 0.14 ms with 1.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
