"""numba's cache is keyed by each kernel's own file: the model's cache directory is named by a
digest of all model sources, so that a change of dynamics.py alone cannot leave simulator.py's
cached kernels running the old physics."""
import shutil
from pathlib import Path

import pytest

from kf_board_ros.model import _jit

MODEL = Path(_jit.__file__).parent


def test_the_digest_follows_every_model_source(tmp_path):
    for path in MODEL.glob('*.py'):
        shutil.copy(path, tmp_path / path.name)
    assert _jit.sources_digest(tmp_path) == _jit.sources_digest()
    dyn = tmp_path / 'dynamics.py'
    dyn.write_text(dyn.read_text() + '\n# a physics change\n')
    assert _jit.sources_digest(tmp_path) != _jit.sources_digest()


@pytest.mark.skipif(not _jit.HAVE_NUMBA, reason='numba not installed')
def test_numba_caches_in_the_digest_directory():
    from numba.core import config
    assert config.CACHE_DIR.endswith(f'kf_board_ros-{_jit.sources_digest()}')
