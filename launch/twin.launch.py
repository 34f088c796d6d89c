"""The twin: sim_node on a parameters file, optionally fed by the sim motor driver.

    ros2 launch kf_board_ros twin.launch.py params_file:=my_board.yaml with_motor_driver:=true

The processes are those of kf_board_ros.lab.processes (the virtual lab runs the same).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

from kf_board_ros.lab import processes
from kf_board_ros.lab.launching import to_action


def generate_launch_description():
    namespace = LaunchConfiguration('namespace')
    return LaunchDescription([
        DeclareLaunchArgument(
            'params_file',
            default_value=PathJoinSubstitution([FindPackageShare('kf_board_ros'), 'config',
                                                'paper_experiment.yaml']),
            description='ROS 2 parameters file of the board (M, m, u, mu, ...; '
                        'config/*.yaml of the package)'),
        DeclareLaunchArgument('namespace', default_value=processes.NAMESPACE,
                              description='namespace of the plant topics'),
        DeclareLaunchArgument(
            'with_motor_driver', default_value='false', choices=['true', 'false'],
            description='also start motor_driver_node (backend sim): motor/torque_command '
                        '-> actuator model -> motor/applied_torque -> sim_node'),
        to_action(processes.sim_node(namespace=namespace,
                                     params_file=LaunchConfiguration('params_file'))),
        to_action(processes.motor_driver_sim(namespace=namespace),
                  condition=IfCondition(LaunchConfiguration('with_motor_driver'))),
    ])
