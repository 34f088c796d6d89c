"""Bounded buffers of live plant samples and the identification run on them (no ROS here).

The identification node converts messages to plain numbers and calls :class:`LiveBuffer`;
:func:`identify_buffer` turns a snapshot into an Experiment and runs the offline pipeline.
"""
from __future__ import annotations

import collections
import math
import threading
from collections.abc import Mapping

import numpy as np

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
from kf_board_ros.ident.calibration import CalibrationResult
from kf_board_ros.ident.errors import DataError, IdentError
from kf_board_ros.ident.pipeline import identify, Identification
from kf_board_ros.model.params import BoardParams


class LiveBuffer:
    """Thread-safe bounded window of the four plant streams.

    Samples older than ``window`` [s] before the newest stamp of their stream are dropped,
    and each stream holds at most ``max_samples``. Non-finite or zero stamps/values are
    refused and counted in ``rejected`` (by stream name); a joint's effort may be NaN (not
    reported), not infinite.
    """

    STREAMS = ('board/pose', 'slider/pose', 'joint_states', 'motor/torque_command')

    def __init__(self, window: float, max_samples: int = 20000) -> None:
        if not (math.isfinite(window) and window > 0):
            raise IdentError(f'window must be > 0 s, got {window!r}')
        self.window = float(window)
        self._lock = threading.Lock()
        self._data = {s: collections.deque(maxlen=max_samples) for s in self.STREAMS}
        self.rejected = dict.fromkeys(self.STREAMS, 0)

    def _add(self, stream: str, stamp: float, values: tuple[float, ...],
             n_required: int | None = None) -> bool:
        """Append one sample; values past the first ``n_required`` may be NaN (optional)."""
        required = values if n_required is None else values[:n_required]
        if not (math.isfinite(stamp) and stamp > 0 and all(math.isfinite(v) for v in required)):
            self.rejected[stream] += 1
            return False
        with self._lock:
            dq = self._data[stream]
            if dq and stamp <= dq[-1][0]:
                self.rejected[stream] += 1   # out of order or duplicate
                return False
            dq.append((stamp, *values))
            while dq and dq[0][0] < stamp - self.window:
                dq.popleft()
        return True

    def add_board(self, stamp: float, x: float, y: float, z: float) -> bool:
        """Board pose [s], [m]; False if refused."""
        return self._add('board/pose', stamp, (x, y, z))

    def add_slider(self, stamp: float, x: float, y: float, z: float) -> bool:
        """Slider pose [s], [m]; False if refused."""
        return self._add('slider/pose', stamp, (x, y, z))

    def add_joint(self, stamp: float, theta: float, effort: float = math.nan) -> bool:
        """Crank angle [s], [rad] and the applied torque [N m] (NaN: not reported; used to
        time command steps, see ``identify(align_commands=True)``); False if refused."""
        if math.isinf(effort):
            self.rejected['joint_states'] += 1
            return False
        return self._add('joint_states', stamp, (theta, effort), n_required=1)

    def add_command(self, stamp: float, torque: float) -> bool:
        """Torque command [s], [N m] (stamp = receive time); False if refused."""
        return self._add('motor/torque_command', stamp, (torque,))

    def counts(self) -> dict[str, int]:
        """Samples held per stream."""
        with self._lock:
            return {s: len(d) for s, d in self._data.items()}

    def clear(self) -> None:
        """Drop every sample."""
        with self._lock:
            for d in self._data.values():
                d.clear()

    def experiment(self, source: str = 'live window') -> Experiment:
        """Snapshot as an Experiment (raises DataError when a stream is empty)."""
        with self._lock:
            arrays = {s: np.array(d, dtype=float) for s, d in self._data.items()}
        for s in ('board/pose', 'slider/pose', 'joint_states'):
            if arrays[s].shape[0] == 0:
                raise DataError(f'{source}: no {s} sample received yet')
        b, sl, j = arrays['board/pose'], arrays['slider/pose'], arrays['joint_states']
        c = arrays['motor/torque_command']
        command = (ScalarSeries.from_arrays(c[:, 0], c[:, 1]) if c.shape[0]
                   else ScalarSeries.empty())
        return Experiment(board=PoseSeries.from_arrays(b[:, 0], b[:, 1:4]),
                          slider=PoseSeries.from_arrays(sl[:, 0], sl[:, 1:4]),
                          crank=JointSeries.from_arrays(j[:, 0], j[:, 1], effort=j[:, 2]),
                          torque_command=command, source=source)


def calibration_prior(inertial_mass: float, se: float) -> CalibrationResult:
    """A calibration result from a known M_c [kg] and its standard error (no friction)."""
    if not (math.isfinite(inertial_mass) and inertial_mass > 0 and math.isfinite(se)
            and se > 0):
        raise IdentError(f'calibration mass must be > 0 kg with se > 0, got {inertial_mass!r}'
                         f' +- {se!r}')
    return CalibrationResult(inertial_mass=inertial_mass, inertial_mass_se=se,
                             friction_force=float('nan'), friction_force_se=float('inf'),
                             cov=np.diag([se * se, np.inf]), g=9.81, takes=())


def identify_buffer(buffer: LiveBuffer, params0: BoardParams, *,
                    total_mass: float | None = None,
                    calibration: CalibrationResult | None = None,
                    free: Mapping[str, tuple[float, float] | None] | None = None,
                    **kwargs) -> Identification:
    """Identify on the buffer's current window (see :func:`kf_board_ros.ident.pipeline.identify`).

    A calibration without friction (from :func:`calibration_prior`) is used for the mass only.
    """
    experiment = buffer.experiment()
    if calibration is not None and not math.isfinite(calibration.friction_force):
        kwargs.setdefault('use_calibration_friction', False)
    return identify(experiment, params0, calibration=calibration, total_mass=total_mass,
                    free=free, **kwargs)
