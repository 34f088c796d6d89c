"""Recordings: typed experiments, rosbag2 reader/writer (MCAP, sqlite3) and checker. No rclpy.

    from kf_board_ros.bag import read_experiment, check_experiment, write_experiment
"""
from .check import CheckReport, Issue, check_bag, check_experiment, read_checked
from .errors import BagCheckError, BagError, BagReadError, BagWriteError
from .experiment import (
    CALIBRATION_TOPICS, PLANT_TOPICS, TOPIC_TYPES, Experiment, JointSeries, PoseSeries,
    ScalarSeries, full_topic)
from .reader import read_experiment, read_raw
from .writer import BagSink, write_calibration_take, write_experiment

__all__ = [
    'BagCheckError', 'BagError', 'BagReadError', 'BagSink', 'BagWriteError', 'CALIBRATION_TOPICS',
    'CheckReport', 'Experiment', 'Issue', 'JointSeries', 'PLANT_TOPICS', 'PoseSeries',
    'ScalarSeries', 'TOPIC_TYPES', 'check_bag', 'check_experiment', 'full_topic', 'read_checked',
    'read_experiment', 'read_raw', 'write_calibration_take', 'write_experiment']
