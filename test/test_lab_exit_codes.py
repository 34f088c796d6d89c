"""The exit status of virtual_lab and real_lab from the exception that ended a run: each
command's table read like ``except`` clauses (a subclass row before its base class's)."""
import signal

import pytest

from kf_board_ros.lab import cli, real
from kf_board_ros.lab.errors import Interrupted, LabError, StageError, TruthError
from kf_board_ros.lab.exit_codes import guarded
from kf_board_ros.lab.preflight import Check
from kf_board_ros.model.errors import ModelError


def _raise(err):
    def call():
        raise err
    return call


@pytest.mark.parametrize('table, err, status, message', [
    (cli.EXIT_CODES, Interrupted(signal.SIGINT), 130, 'virtual_lab: interrupted'),
    (cli.EXIT_CODES, TruthError('bad effect'), 2, 'virtual_lab: error: bad effect'),
    (cli.EXIT_CODES, StageError('no bag'), 3, 'virtual_lab: FAILED: no bag'),
    (cli.EXIT_CODES, ModelError('bad M'), 3, 'virtual_lab: FAILED: bad M'),
    (cli.EXIT_CODES, OSError('disk full'), 3, 'virtual_lab: FAILED: disk full'),
    (real.EXIT_CODES, Interrupted(signal.SIGTERM), 130, 'real_lab: interrupted'),
    (real.EXIT_CODES, real.PreflightError([Check('brick reachable', False, 'timeout', 'x')]),
     4, 'real_lab: pre-flight failed: brick reachable (timeout)'),
    (real.EXIT_CODES, LabError('child died'), 3, 'real_lab: FAILED: child died'),
    (real.EXIT_CODES, TruthError('no truth'), 3, 'real_lab: FAILED: no truth'),
])
def test_each_exception_gives_its_status_and_message(table, err, status, message, capsys):
    command = 'real_lab' if table is real.EXIT_CODES else 'virtual_lab'
    assert guarded(command, table, _raise(err)) == (status, None)
    assert capsys.readouterr().err.startswith(message)


def test_a_result_passes_and_other_exceptions_propagate(capsys):
    assert guarded('virtual_lab', cli.EXIT_CODES, lambda: 'report') == (0, 'report')
    with pytest.raises(KeyError):
        guarded('virtual_lab', cli.EXIT_CODES, _raise(KeyError('bug')))
    assert capsys.readouterr().err == ''


def test_bad_options_exit_2_with_the_message(tmp_path, capsys):
    (tmp_path / 'run').mkdir()
    (tmp_path / 'run' / 'x').write_text('')
    assert real.main(['--run-dir', str(tmp_path / 'run'), '--total-mass', '0.17']) == 2
    assert 'exists and is not empty' in capsys.readouterr().err
    assert cli.main(['--out', str(tmp_path), '--params', str(tmp_path / 'missing.yaml'),
                     '--no-figures']) == 2
    assert capsys.readouterr().err.startswith('virtual_lab: error: ')
