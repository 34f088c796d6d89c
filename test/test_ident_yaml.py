"""Parameters YAML: identify/doctor read a file as every node does (rcl's scalar typing, not
YAML 1.1); garbage, truncation, recursive aliases and extreme values give one-line errors."""
import math
from pathlib import Path

import numpy as np
import pytest

from kf_board_ros.model.errors import ParameterError
from kf_board_ros.model.params import BoardParams, load_params, load_ros_yaml, rcl_scalar

ROOT = Path(__file__).resolve().parents[1]
SCALARS = ['1e-1', '1.0e-1', '0x10', '010', '08', 'yes', 'Y', 'tRUE', 'On', '.inf', '-.Inf',
           '.NaN', 'inf', 'nan', 'infinity', '1_000', '1e999', '1e-999', '+5', '0.5e1', '~',
           'null', '1:30', '2e3', '-1E-2', '0o17', '0b101', '0x1p3', '1.', '.5', '-0', '0.',
           '9223372036854775807', '9223372036854775808', '-0x10', 'exact', '"1e-1"', "'5'",
           '!!str 5', '[1, 2]', '[1e-1, 2.0]']


def _params_file(path: Path, body: str) -> Path:
    path.write_text('/**:\n  ros__parameters:\n' + body)
    return path


@pytest.mark.ros
def test_scalars_are_typed_as_rcl_types_them(ros_context, tmp_path):
    """The reference is rcl itself: a Node given the same file with --params-file."""
    import rclpy
    from rclpy.node import Node
    body = ''.join(f'    p{i}: {text}\n' for i, text in enumerate(SCALARS))
    path = _params_file(tmp_path / 'p.yaml', body)
    context = rclpy.context.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context)
    try:
        node = Node('yaml_probe', context=context,
                    automatically_declare_parameters_from_overrides=True)
        try:
            theirs = {n: node.get_parameter(n).value for n in (f'p{i}' for i in
                                                             range(len(SCALARS)))}
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    doc = load_ros_yaml(path.read_text())
    ours = doc['/**']['ros__parameters']
    for i, text in enumerate(SCALARS):
        a, b = ours[f'p{i}'], theirs[f'p{i}']
        if isinstance(b, float) and math.isnan(b):
            assert isinstance(a, float) and math.isnan(a), text
            continue
        b = list(b) if not isinstance(b, (str, bool, int, float)) else b
        assert type(a) is type(b) and a == b, f'{text}: ours {a!r}, rcl {b!r}'


def test_exponent_without_a_dot_is_a_float_for_identify(tmp_path):
    path = _params_file(tmp_path / 'p.yaml', '    M: 1e-1\n    m: 5e-2\n    mu: 8E-2\n')
    params = load_params(path)
    assert (params.M, params.m, params.mu) == (0.1, 0.05, 0.08)
    assert rcl_scalar('1e-1') == 0.1 and rcl_scalar('010') == 8 and rcl_scalar('~') == '~'


@pytest.mark.parametrize('body, match', [
    ('    a: &x [*x]\n', 'recursive YAML alias'),
    ('    a: &x {b: *x}\n', 'recursive YAML alias'),
    ('    M: 1e999\n', 'M: expected a number'),          # rcl: out of range -> a string
    ('    M: .nan\n', 'M: must be finite'),
    ('    M: .inf\n', 'M: must be finite'),
    ('    M: 1e300\n', 'M: .* is outside'),
    ('    M: -0\n', 'M: .* is outside'),
    ('    M: 0x7fffffffffffffff\n', 'M: .* is outside'),
    ('    M:\n', 'M: no value'),
    ('    M: [0.1]\n', 'M: expected a number'),
    ('    M: "0.1"\n', 'M: expected a number'),
    ('    M: 0.1\n  ros__parameters:\n', 'not valid YAML|ros__parameters'),
])
def test_bad_values_give_one_line_errors(tmp_path, body, match):
    path = _params_file(tmp_path / 'p.yaml', body)
    with pytest.raises(ParameterError, match=match) as err:
        load_params(path)
    assert '\n' not in str(err.value)


def test_garbage_bombs_and_truncation_never_crash(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / 'p.yaml'
    cases = [bytes(rng.integers(0, 256, 400, dtype=np.uint8)), b'\xff\xfe\x00M: 1',
             b'[' * 50000, b'a: ' + b'{b: ' * 20000,
             b'a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n'
             b'c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\nd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\n'
             b'e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n',
             b'---\na: 1\n---\nb: 2\n', b'', b'\x00\x01']
    for case in cases:
        path.write_bytes(case)
        with pytest.raises(ParameterError) as err:
            load_params(path)
        assert '\n' not in str(err.value), str(err.value)
    text = (ROOT / 'config' / 'paper_experiment.yaml').read_text()
    for n in range(0, len(text), 7):          # every truncation: a BoardParams or one line
        path.write_text(text[:n])
        try:
            assert isinstance(load_params(path), BoardParams)
        except ParameterError as err:
            assert '\n' not in str(err)


def test_identify_and_doctor_refuse_a_recursive_alias_in_one_line(tmp_path, capsys):
    from kf_board_ros.doctor.cli import main as doctor_main
    from kf_board_ros.ident.cli import main as identify_main
    path = _params_file(tmp_path / 'p.yaml', '    M: &x {b: *x}\n')
    assert identify_main([str(tmp_path / 'nobag'), '--params', str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'recursive YAML alias' in err, err
    assert doctor_main([str(tmp_path / 'nobag'), '--params', str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'recursive YAML alias' in err, err
