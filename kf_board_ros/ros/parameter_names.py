"""Each kf_board_ros node's own parameter names (not the model's), one table per node.

ROS-free and import-free on purpose: the model loader (kf_board_ros.model.params) reads
:func:`node_parameter_names` to skip the node keys of a parameters file shared by nodes and
offline tools while still refusing a typo, and must not import ROS (test_architecture checks
this module stays so). Each node names its table (``ShellNode.parameter_names``) and
``ShellNode.refuse_unknown_parameters`` checks at start-up that the node declared exactly that
table beside model parameters, so a parameter added to a node and not here (or left here after
the node dropped it) fails that node's start and tests.
"""
from __future__ import annotations

SIM_NODE = ('rate', 'sim_time', 'rate_factor', 'frame_id', 'applied_torque_timeout',
            'max_applied_torque')
MOTOR_DRIVER_NODE = (
    'backend', 'transport', 'host', 'port', 'serial_device', 'serial_number', 'wifi_discovery',
    'beacon_bind', 'beacon_port', 'motor_port', 'gear_ratio', 'stall_torque', 'no_load_speed',
    'command_timeout', 'max_torque', 'rate', 'reply_timeout', 'connect_timeout',
    'reconnect_max_delay', 'compensate_back_emf', 'power_dither', 'torque_speed_curve',
    'velocity_filter', 'diagnostics_period', 'autostart')
MOCAP_NODE = ('server_address', 'local_address', 'multicast', 'multicast_group', 'command_port',
              'data_port', 'rigid_bodies', 'frame_id', 'up_axis', 'autostart')
RECORDER_NODE = ('output', 'storage', 'plant_namespace', 'topics', 'flush_period',
                 'min_free_bytes', 'fsync', 'depth', 'ready_topics')
REPLAYER_NODE = ('bag', 'rate', 'start_offset', 'loop', 'clock', 'restamp', 'topics', 'delay',
                 'wait_for_subscribers', 'recover')
IDENTIFICATION_NODE = ('window', 'fit_period', 'total_mass', 'calibration_mass',
                       'calibration_mass_se', 'command_at_effort', 'params_out')
TORQUE_PROFILE_NODE = ('torque_profile_times', 'torque_profile_values', 'duration', 'rate',
                       'wait_for_subscribers', 'start_delay')
BOARD_VIZ_NODE = ('sources', 'colors', 'frame_id', 'rate', 'path_length', 'path_min_step',
                  'spacing', 'publish_tf', 'crank_offset', 'board_size', 'slider_size')

#: parameters rclpy itself declares or reads on every node (a shared file may set them)
ROS_PARAMETERS = frozenset({'use_sim_time', 'start_type_description_service'})

#: node name -> its table
NODES: dict[str, tuple[str, ...]] = {
    'sim_node': SIM_NODE, 'motor_driver_node': MOTOR_DRIVER_NODE, 'mocap_node': MOCAP_NODE,
    'recorder': RECORDER_NODE, 'replayer': REPLAYER_NODE,
    'identification_node': IDENTIFICATION_NODE, 'torque_profile_node': TORQUE_PROFILE_NODE,
    'board_viz_node': BOARD_VIZ_NODE}


def node_parameter_names() -> frozenset[str]:
    """Every parameter name of some kf_board_ros node, rclpy's own included (model
    parameters not included)."""
    return ROS_PARAMETERS | frozenset(name for names in NODES.values() for name in names)
