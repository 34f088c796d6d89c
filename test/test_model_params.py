"""Parameters: the shipped files, validation naming the key, the YAML round trip."""
import math
from pathlib import Path

import pytest

from kf_board_ros.model.errors import ParameterError
from kf_board_ros.model.params import BoardParams, load_params, read_ros_parameters, to_ros_yaml

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def test_paper_files_hold_the_paper_values():
    sim = load_params(CONFIG / 'paper_simulation.yaml')
    assert (sim.M, sim.m, sim.r, sim.l, sim.I, sim.d_c, sim.g) == (
        0.2, 0.2, 0.025, 0.085, 2.0e-5, 0.01, 9.81)
    assert sim.mu == 0.3 and sim.torque == 0.3
    assert sim.slider_angle == pytest.approx(math.pi / 6)
    exp = load_params(CONFIG / 'paper_experiment.yaml')
    assert (exp.M, exp.m, exp.torque, exp.mu) == (0.111, 0.059, 0.182, 0.08)
    assert exp.slider_angle == pytest.approx(math.pi / 9)
    assert exp == BoardParams.paper_experiment().replace(mu_s=0.08)
    assert sim.replace(mu_s=None) == BoardParams.paper_simulation()


@pytest.mark.parametrize('key, value', [
    ('M', -0.1), ('m', 0.0), ('r', 0.09), ('mu', -0.01), ('I', float('nan')),
    ('d_c', float('inf')), ('slider_angle', 2.0), ('mu_s', 0.1), ('kinematics', 'fast'),
    ('contact_loss', 'bounce'), ('torque', 'a lot'), ('rod_mass_fraction', 1.0),
    ('gravity_sign_erratum', 1),
])
def test_bad_values_are_rejected_naming_the_key(key, value):
    with pytest.raises(ParameterError, match=rf'^{key}\b'):
        BoardParams(**{key: value})


def test_unknown_key_in_file_is_rejected_naming_it(tmp_path):
    f = tmp_path / 'p.yaml'
    f.write_text('/**:\n  ros__parameters:\n    M: 0.2\n    mass_of_moon: 7.3e22\n')
    with pytest.raises(ParameterError, match='mass_of_moon'):
        load_params(f)


def test_node_keys_are_tolerated_and_node_sections_apply(tmp_path):
    f = tmp_path / 'p.yaml'
    f.write_text('/**:\n  ros__parameters:\n    M: 0.3\n    rate: 200.0\n'
                 'sim_node:\n  ros__parameters:\n    m: 0.1\n'
                 'other_node:\n  ros__parameters:\n    m: 0.9\n')
    p = load_params(f, node_name='sim_node')
    assert (p.M, p.m) == (0.3, 0.1)


@pytest.mark.parametrize('text', ['', 'just text', '/**: {ros__parameters: [1, 2]}',
                                  '/**:\n  params: {}\n', '{{{'])
def test_malformed_files_give_clear_errors(tmp_path, text):
    f = tmp_path / 'bad.yaml'
    f.write_text(text)
    with pytest.raises(ParameterError):
        load_params(f)


def test_missing_file_is_a_parameter_error(tmp_path):
    with pytest.raises(ParameterError, match='cannot read'):
        read_ros_parameters(tmp_path / 'none.yaml')


def test_yaml_round_trip(tmp_path):
    p = BoardParams.paper_experiment().replace(viscous_friction=0.3, mu_s=0.1,
                                               contact_loss='literal')
    f = tmp_path / 'out.yaml'
    f.write_text(to_ros_yaml(p, header='identified'))
    assert load_params(f) == p


def test_frozen():
    p = BoardParams()
    with pytest.raises(AttributeError):
        p.M = 1.0  # type: ignore[misc]
    with pytest.raises(ParameterError, match='nonsense'):
        p.replace(nonsense=1)


def test_the_loader_skips_each_nodes_own_parameters_and_nothing_else():
    from kf_board_ros.ros.parameter_names import NODES
    for node, names in NODES.items():
        p = BoardParams.from_mapping({'M': 0.3, **{n: 1.0 for n in names}})
        assert p.M == 0.3, node
    assert BoardParams.from_mapping({'M': 0.3, 'use_sim_time': True}).M == 0.3   # rclpy's own
    with pytest.raises(ParameterError, match='^rate: unknown parameter'):
        BoardParams.from_mapping({'M': 0.3, 'rate': 1.0}, ignore=())
