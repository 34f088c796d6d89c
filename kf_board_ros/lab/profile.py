"""The experiment's torque profile lives in the model core (:mod:`kf_board_ros.model.profile`);
this name is kept for the lab's earlier importers."""
from kf_board_ros.model.profile import ProfileError, TorqueProfile, profile_arrays

__all__ = ['ProfileError', 'TorqueProfile', 'profile_arrays']
