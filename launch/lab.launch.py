"""The real lab: motor_driver_node (ev3 back end) and mocap_node, optionally the recorder.

    ros2 launch kf_board_ros lab.launch.py ev3_transport:=usb \
        server_address:=192.168.1.10 local_address:=192.168.1.20
    ros2 launch kf_board_ros lab.launch.py record:=true bag:=runs/take01

Both nodes are lifecycle nodes brought to active by their autostart parameter. Against the
virtual rig (virtual_rig.launch.py) the defaults fit: brick on 127.0.0.1:5555, Motive on
127.0.0.1 (ports 1510/1511, multicast). The processes are those of kf_board_ros.lab.processes.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration

from kf_board_ros.lab import processes
from kf_board_ros.lab.launching import to_action

ARGUMENTS = [
    ('namespace', processes.NAMESPACE, 'namespace of the plant topics', None),
    ('ev3_transport', 'tcp', 'EV3 link: tcp (WiFi, emulator), serial (Bluetooth RFCOMM), usb',
     ['tcp', 'serial', 'usb']),
    ('ev3_host', '127.0.0.1', 'EV3 address (transport tcp)', None),
    ('ev3_port', '5555', 'EV3 TCP port (transport tcp)', None),
    ('serial_device', '/dev/rfcomm0', 'serial device (transport serial)', None),
    ('motor_port', 'A', 'EV3 output port of the crank motor', ['A', 'B', 'C', 'D']),
    ('server_address', '127.0.0.1', 'address of the Motive PC (NatNet server)', None),
    ('local_address', '127.0.0.1', "this PC's address on the LAN facing the Motive PC", None),
    ('command_port', '1510', 'NatNet command port', None),
    ('data_port', '1511', 'NatNet data port', None),
    ('multicast', 'true', 'NatNet multicast (false: unicast)', ['true', 'false']),
    ('multicast_group', '239.255.42.99', 'NatNet multicast group', None),
    ('record', 'false', 'also record the plant topics into bag', ['true', 'false']),
    ('bag', 'runs/take', 'output bag directory of the recorder (record:=true)', None),
]


def generate_launch_description():
    c = {name: LaunchConfiguration(name) for name, *_ in ARGUMENTS}
    declared = [DeclareLaunchArgument(name, default_value=default, description=text,
                                      **({'choices': choices} if choices else {}))
                for name, default, text, choices in ARGUMENTS]
    return LaunchDescription([
        *declared,
        to_action(processes.motor_driver_ev3(
            namespace=c['namespace'], transport=c['ev3_transport'], host=c['ev3_host'],
            port=c['ev3_port'], serial_device=c['serial_device'], motor_port=c['motor_port'])),
        to_action(processes.mocap(
            namespace=c['namespace'], server_address=c['server_address'],
            local_address=c['local_address'], command_port=c['command_port'],
            data_port=c['data_port'], multicast=c['multicast'],
            multicast_group=c['multicast_group'])),
        to_action(processes.recorder('take', c['bag'], plant_namespace=c['namespace']),
                  condition=IfCondition(c['record'])),
    ])
