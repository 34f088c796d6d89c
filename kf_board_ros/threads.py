"""Thread budget of the command-line tools: BLAS threads off the simulation threads' cores.

``identify`` and ``doctor`` run their window simulations on ``--workers`` threads (the compiled
integrator releases the GIL) and do linear algebra (least-squares Jacobians, SVDs) in between. A
multi-threaded BLAS then starts one more thread per core in every call and competes with the
simulation threads: measured 1.5-1.8x slower on 2 cores than with one BLAS thread (issue 14).
So each CLI calls :func:`limit_blas_threads` once, first thing in ``main``; a library user keeps
full control (nothing here runs at import).
"""
from __future__ import annotations

import os

ENV_VAR = 'KF_BOARD_BLAS_THREADS'
_ENV_LIMITS = ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS',
               'BLIS_NUM_THREADS', 'VECLIB_MAXIMUM_THREADS', 'NUMEXPR_NUM_THREADS')
_state: dict[str, object] = {}


def limit_blas_threads(n: int | None = None) -> int:
    """Limit BLAS / OpenMP thread pools of this process to ``n`` threads (default 1, or the
    integer in $KF_BOARD_BLAS_THREADS); returns the limit applied.

    Applied at run time through threadpoolctl (BLAS libraries already loaded by numpy/scipy)
    and, for child processes, through the usual environment variables (not overriding any the
    user set). Idempotent.
    """
    if n is None:
        text = os.environ.get(ENV_VAR, '1')
        try:
            n = int(text)
        except ValueError as err:
            raise ValueError(f'${ENV_VAR} must be a positive integer, got {text!r}') from err
    if n < 1:
        raise ValueError(f'BLAS thread limit must be >= 1, got {n}')
    for var in _ENV_LIMITS:
        os.environ.setdefault(var, str(n))
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a requirement
        return n
    # kept referenced: the limit holds for the life of the process
    _state['limits'] = threadpool_limits(limits=n, user_api='blas')
    return n
