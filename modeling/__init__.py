"""Telescale's modeling: metrics, the trials table, BPR and priors, optimal scales, statistics, plots."""

import os

# one BLAS thread per process unless the user says otherwise, as for the middleware (the reason and
# the measurement are in teleop_core/__init__.py): modeling is also used on its own
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
