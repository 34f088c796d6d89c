"""numba's njit when available, else a no-op decorator (the same code then runs as Python).

Set ``KF_BOARD_NO_JIT=1`` to force pure Python (for debugging, coverage, or a machine without
numba); numba's own ``NUMBA_DISABLE_JIT=1`` works as well.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

try:  # pragma: no cover - exercised by the environment, not by a test
    if os.environ.get('KF_BOARD_NO_JIT') == '1':
        raise ImportError('disabled by KF_BOARD_NO_JIT')
    from numba import njit as _njit
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _njit = None
    HAVE_NUMBA = False


def njit(*args: Any, **kwargs: Any) -> Callable[..., Any]:
    """``numba.njit(cache=True, ...)`` or identity."""
    if _njit is None:
        if args and callable(args[0]):
            return args[0]
        return lambda f: f
    kwargs.setdefault('cache', True)
    kwargs.setdefault('error_model', 'numpy')
    if args and callable(args[0]):
        return _njit(**kwargs)(args[0])
    return _njit(*args, **kwargs)
