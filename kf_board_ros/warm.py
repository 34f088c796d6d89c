"""Compile the numba kernels into their on-disk cache, once, under a lock processes share.

``python -m kf_board_ros.warm`` compiles the kernels of the copy of the package it imports.
numba's cache belongs to one copy of the sources (``kf_board_ros.model._jit``): the checkout's
tests and the installed console scripts (``sim_node``, ``doctor``, ...) each have their own. A
cold cache costs about 23 s of CPU (over 200 s wall at load 18) in the first process that
touches the simulator: a node then ignores Ctrl-C until the compile ends and a test's stop
timeout kills it. So the bootstrap warms the installed copy right after installing it, and
the test session warms the checkout before any test (``test/conftest.py``).
"""
from __future__ import annotations

import fcntl
import os
import sys


def warm() -> bool:
    """Compile (or load) every kernel of this copy of the package; False without numba."""
    from kf_board_ros.model import _jit
    if not _jit.HAVE_NUMBA:
        return False
    import numpy as np
    from numba.core import config as numba_config
    os.makedirs(numba_config.CACHE_DIR, exist_ok=True)
    with open(os.path.join(numba_config.CACHE_DIR, 'warm.lock'), 'a') as lock:
        # the first process compiles and writes the cache, the others wait and then load it
        fcntl.flock(lock, fcntl.LOCK_EX)
        from kf_board_ros.doctor.alt_truth import AltBoard, simulate_alt
        from kf_board_ros.model.params import BoardParams
        from kf_board_ros.model.simulator import BoardStepper, simulate
        params = BoardParams()
        simulate(params, 0.05)
        simulate(params.replace(floor_slope=0.01), 0.05)    # the general kernel (an effect on)
        BoardStepper(params).advance(0.01)
        simulate_alt(AltBoard(), 0.05, np.array([0.0, 0.05]),
                     (np.array([0.0]), np.array([0.3])))
    return True


def main() -> int:
    import kf_board_ros
    where = os.path.dirname(kf_board_ros.__file__)
    done = warm()
    print(f'kf_board_ros kernels {"compiled" if done else "not compiled (no numba)"}: {where}',
          file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
