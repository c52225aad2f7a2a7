"""Thread counts of torch and the BLAS libraries, pinned in one place.

The networks here are tiny ([5, 8, 4] ReLU, a few hundred samples per batch):
each call is dominated by thread start-up and synchronisation, so torch's
default of one thread per core makes a run about ten times slower on two
cores (measured: ``grid`` 12.7 ms against 1.2 ms per step). Every entry point
(``run``, ``train``, ``bench`` and their Python functions) runs inside
:func:`pinned`. ``MJADAPT_TORCH_THREADS`` overrides the count (validated in
:mod:`mjadapt.envvars`).
"""

from __future__ import annotations

import contextlib
import os

from mjadapt import envvars

#: BLAS/OpenMP variables read when numpy/torch load (set only if the user has not).
BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def count() -> int:
    """The torch thread count to use (``MJADAPT_TORCH_THREADS``, default 1; EnvVarError if invalid)."""
    return envvars.torch_threads()


def set_env_defaults() -> None:
    """Default the BLAS thread variables to :func:`count`; must run before numpy loads to act.
    Runs on ``import mjadapt``, so an invalid count falls back to 1 here and is reported by
    :func:`mjadapt.envvars.check` at the entry points."""
    for var in BLAS_VARS:
        os.environ.setdefault(var, str(envvars.torch_threads_or_default()))


@contextlib.contextmanager
def pinned():
    """Run the body with torch on :func:`count` threads; restores the caller's setting."""
    import torch  # lazy: ``import mjadapt`` runs this module before numpy, and must not load torch

    old = torch.get_num_threads()
    torch.set_num_threads(count())
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel op
        torch.set_num_interop_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)
