"""numba's njit (and literally) when available, else no-ops (the same code then runs as Python).

Set ``KF_BOARD_NO_JIT=1`` to force pure Python (for debugging, coverage, or a machine without
numba); numba's own ``NUMBA_DISABLE_JIT=1`` works as well.

numba's on-disk cache (``cache=True``) is keyed by the source file of each compiled function
only: a kernel of simulator.py that calls dynamics.py would be loaded from the cache after a
change of dynamics.py alone, running the old physics. So the cache lives in a directory named
by a digest of the model's sources (under ``NUMBA_CACHE_DIR`` when set, else in this package's
``__pycache__``): any change of a model file starts a fresh cache.
"""
from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

try:  # pragma: no cover - exercised by the environment, not by a test
    if os.environ.get('KF_BOARD_NO_JIT') == '1':
        raise ImportError('disabled by KF_BOARD_NO_JIT')
    from numba import literally, njit as _njit
    from numba.core import config as _numba_config
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _njit = None
    _numba_config = None
    HAVE_NUMBA = False

    def literally(obj: Any) -> Any:
        """numba.literally (compile a specialisation per value of a constant argument); the
        value itself in pure Python."""
        return obj


def sources_digest(folder: str | Path | None = None) -> str:
    """Digest of the model package's Python sources (the kernels and what they call), or of
    the ``*.py`` files of ``folder``."""
    h = hashlib.sha256()
    for path in sorted(Path(folder or Path(__file__).parent).glob('*.py')):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _use_digest_cache_dir() -> None:
    base = os.environ.get('NUMBA_CACHE_DIR') or str(Path(__file__).parent / '__pycache__')
    _numba_config.CACHE_DIR = os.path.join(base, f'kf_board_ros-{sources_digest()}')


if HAVE_NUMBA:  # pragma: no branch
    _use_digest_cache_dir()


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
