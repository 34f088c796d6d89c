"""BLAS thread limit of the CLIs (kf_board_ros.threads)."""
import subprocess
import sys
from pathlib import Path

import pytest

from kf_board_ros.threads import limit_blas_threads

CHILD = """
import numpy, scipy.linalg
from threadpoolctl import threadpool_info
from kf_board_ros.threads import limit_blas_threads
print(limit_blas_threads())
print(sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
"""


def _run(env_extra):
    import os
    env = {k: v for k, v in os.environ.items() if not k.endswith('_NUM_THREADS')}
    env['PYTHONPATH'] = str(Path(__file__).resolve().parents[1])
    env.update(env_extra)
    out = subprocess.run([sys.executable, '-c', CHILD], capture_output=True, text=True,
                         env=env, timeout=120, check=True)
    return out.stdout.split('\n')


def test_limit_applies_to_loaded_blas_and_honours_the_env_var():
    pytest.importorskip('threadpoolctl')
    lines = _run({})
    assert lines[0] == '1' and lines[1] == '[1]'
    lines = _run({'KF_BOARD_BLAS_THREADS': '2'})
    assert lines[0] == '2' and lines[1] in ('[2]', '[1]')   # [1]: a 1-core BLAS build


def test_bad_limits_are_errors(monkeypatch):
    with pytest.raises(ValueError, match='>= 1'):
        limit_blas_threads(0)
    monkeypatch.setenv('KF_BOARD_BLAS_THREADS', 'many')
    with pytest.raises(ValueError, match='KF_BOARD_BLAS_THREADS'):
        limit_blas_threads()


def test_the_doctor_and_identify_clis_call_it():
    root = Path(__file__).resolve().parents[1] / 'kf_board_ros'
    for cli in ('doctor/cli.py', 'ident/cli.py'):
        assert 'limit_blas_threads()' in (root / cli).read_text()
