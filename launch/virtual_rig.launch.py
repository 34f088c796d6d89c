"""The virtual rig: the hidden truth board behind an EV3 emulator and a NatNet emulator.

    ros2 launch kf_board_ros virtual_rig.launch.py            # then, in another shell:
    ros2 launch kf_board_ros lab.launch.py                    # the real nodes against it

Loopback only. The truth file holds the hidden board (section truth_board) and the lab's
instruments (section virtual_lab). The process is the one of kf_board_ros.lab.processes that
the virtual lab (virtual_lab / bash run.sh) also runs.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

from kf_board_ros.lab import processes
from kf_board_ros.lab.launching import to_action


def generate_launch_description():
    c = {name: LaunchConfiguration(name) for name in
         ('truth', 'ev3_port', 'natnet_command_port', 'data_port', 'multicast_group')}
    return LaunchDescription([
        DeclareLaunchArgument(
            'truth', default_value=PathJoinSubstitution([FindPackageShare('kf_board_ros'),
                                                         'config', 'lab_truth.yaml']),
            description='truth file (sections truth_board: the hidden board, virtual_lab: '
                        'the instruments)'),
        DeclareLaunchArgument('ev3_port', default_value='5555',
                              description='TCP port of the emulated EV3 brick'),
        DeclareLaunchArgument('natnet_command_port', default_value='1510',
                              description='UDP command port of the emulated Motive'),
        DeclareLaunchArgument('data_port', default_value='1511',
                              description='UDP data port of the emulated Motive'),
        DeclareLaunchArgument('multicast_group', default_value='239.255.42.99',
                              description='NatNet multicast group'),
        to_action(processes.truth_board(
            c['truth'], ev3_port=c['ev3_port'], natnet_command_port=c['natnet_command_port'],
            data_port=c['data_port'], multicast_group=c['multicast_group'])),
    ])
