"""VLP Hub."""

import os

# The service parallelises across requests and threads: one BLAS thread per caller keeps
# numpy's small matrix operations from oversubscribing the cores (must be set before numpy is
# first imported; an explicit setting in the environment wins).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
