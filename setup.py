"""ament_python package setup for kf_board_ros."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'kf_board_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/rviz', glob('rviz/*.rviz')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    package_data={package_name: ['data/*']},
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='kf_board_ros developers',
    maintainer_email='kf-board-ros@example.org',
    description='Digital twin and hardware bridge for the KF board (LEGO EV3 friction board).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'sim_node = kf_board_ros.ros.sim_node:main',
            'motor_driver_node = kf_board_ros.ros.motor_driver_node:main',
            'mocap_node = kf_board_ros.ros.mocap_node:main',
            'recorder = kf_board_ros.ros.recorder_node:main',
            'replayer = kf_board_ros.ros.replayer_node:main',
            'identification_node = kf_board_ros.ros.identification_node:main',
            'identify = kf_board_ros.ident.cli:main',
            'doctor = kf_board_ros.doctor.cli:main',
            'ev3_emulator = kf_board_ros.ev3.emulator_cli:main',
            'natnet_emulator = kf_board_ros.mocap.emulator_cli:main',
            'motive_csv_to_bag = kf_board_ros.mocap.csv_to_bag:main',
            'gait_sweep = kf_board_ros.model.sweep_cli:main',
            'virtual_lab = kf_board_ros.lab.cli:main',
            'torque_profile_node = kf_board_ros.ros.torque_profile_node:main',
            'truth_board = kf_board_ros.lab.truth_board:main',
            'real_lab = kf_board_ros.lab.real:main',
            'board_viz_node = kf_board_ros.ros.board_viz_node:main',
        ],
    },
)
