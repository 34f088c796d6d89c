"""Errors of the model core."""


class ModelError(ValueError):
    """Base class of the model core's errors."""


class ParameterError(ModelError):
    """A model parameter is missing, unknown or out of range; the message names the key."""


class SimulationError(ModelError):
    """The simulation cannot continue (inconsistent friction mode, contact lost in 'stop'
    mode...)."""


class ContactLostError(SimulationError):
    """The board lost contact with the floor (N <= 0) and the contact policy is 'stop'."""

    def __init__(self, t: float, normal_force: float) -> None:
        super().__init__(
            f'contact lost at t = {t:.6f} s (normal force {normal_force:.4g} N <= 0): the 2-DOF '
            "model cannot represent a hop; use contact_loss 'free' or 'literal' to continue")
        self.t = t
        self.normal_force = normal_force
