"""The measurement model: what the sensors see of a simulated board, over shooting windows.

One model for the identification fit, its held-out free run and the model doctor.

Measured channels (:data:`CHANNELS`, see :mod:`kf_board_ros.ident.data`): board marker x,
slider marker (x, z), encoder crank angle. A span simulated by the core simulator (events
located) from time t0 and model state y0 = (x1, theta, v, omega, 0, 0) predicts

    x1      = x1(t - tau)                             (board marker; its offset is in x1_0)
    slider  = (x2, z2)(t - tau) + (slider_offset_x, slider_offset_z)     (slider marker)
    theta   = theta(t) + encoder_offset

with tau = ``sensor_latency`` (mocap stamps lag the encoder by tau) and the torque of the
data's command table (zero-order hold from t0) or ``params.torque`` for a constant command.
The measurement parameters are a mapping with the keys of :data:`MEASUREMENT_PARAMS` and
``sensor_latency`` (:func:`measurement` completes one).

Shooting windows (:func:`shooting_windows`): the data are cut at :func:`window_edges`; a window
owns the samples in [a, b) and is simulated over [ws, we] = [a - pad, b + pad] from its own
state (x1 marker [m], theta encoder [rad], v [m/s], omega [rad/s]) at ws (:data:`STATE_NAMES`).

Several takes of one board (:func:`join_takes`) share one time axis, takes TAKE_GAP apart:
each keeps its own window states and its own offsets (``<offset>@<k>`` for take k >= 1), no
window spans two takes, and a take recorded with the board turned around (heading -1, from the
board's yaw in the mocap frame relative to the first take's) has its x channels mirrored into
the board frame. The floor turns with the mocap frame, not with the board: in take k the model
runs with ``floor_slope`` times its heading (:func:`take_params`); a direction-dependent
friction, a property of the board, is the same in every take.

Residual layout (:class:`Layout`), the same for the fit and everything that reads its result:
per window, in window order, the whitened residuals (prediction - data) / sigma of its x1,
slider_x, slider_z and theta samples (each in sample order); then the prior residuals
(:class:`Prior`: (model - measured) / se); then, in the fit only, the weak priors of the window
states. A :class:`Layout` names each row's channel (an index into CHANNELS, :data:`PRIOR` or
:data:`STATE_PRIOR`), window and sample time.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from kf_board_ros.ident.calibration import CalibrationResult
from kf_board_ros.ident.data import CHANNELS, FitData
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.model import registry
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

#: the measurement parameters besides sensor_latency (a BoardParams field): marker and
#: encoder offsets [m, m, rad] (kf_board_ros.model.registry)
MEASUREMENT_PARAMS = tuple(p.name for p in registry.MEASUREMENT_PARAMETERS)
#: the components of a window state
STATE_NAMES = ('x1', 'theta', 'v', 'omega')
#: channel codes of non-sample rows of a residual (:class:`Layout`)
PRIOR = -1
STATE_PRIOR = -2
STEP_SETTLE = 0.02   # [s] a window begins this long after a command step (window_edges)
#: half width [s] of the local fits that estimate a window's initial state from the data
_BOARD_HALF = 0.05
_ENCODER_HALF = 0.06
#: fewest board and encoder samples of a usable window
_MIN_SAMPLES = 3


# --------------------------------------------------------------------------- traces
@dataclasses.dataclass(frozen=True)
class ChannelTrace:
    """One measured channel and the model's prediction: t [s], y, yhat (same units).

    ref: a reference subtracted from both for display and the fit % (the model board x for
    the slider x channel, so that it shows the slider relative to the board), or None.
    """

    t: np.ndarray
    y: np.ndarray
    yhat: np.ndarray
    ref: np.ndarray | None = None

    def shown(self) -> tuple[np.ndarray, np.ndarray]:
        """(y, yhat) minus the reference."""
        if self.ref is None:
            return self.y, self.yhat
        return self.y - self.ref, self.yhat - self.ref

    def nrmse_fit(self) -> float:
        """NRMSE fit percentage 100 (1 - |y - yhat| / |y - mean(y)|) (MATLAB's compare)."""
        y, _ = self.shown()
        den = float(np.linalg.norm(y - y.mean()))
        if den == 0.0 or self.y.size == 0:
            return float('nan')
        return 100.0 * (1.0 - float(np.linalg.norm(self.y - self.yhat)) / den)

    def rmse(self) -> float:
        """Root-mean-square error (units of y)."""
        return float(np.sqrt(np.mean((self.y - self.yhat) ** 2))) if self.y.size else float('nan')


# --------------------------------------------------------------------------- measurement
def measurement(meas: Mapping[str, float] | None, params: BoardParams) -> dict[str, float]:
    """The measurement parameters complete: offsets missing from ``meas`` are 0, a missing
    ``sensor_latency`` is ``params.sensor_latency``; the offsets of later takes
    (``<offset>@<k>``) are kept."""
    meas = meas or {}
    out = {n: float(meas.get(n, 0.0)) for n in MEASUREMENT_PARAMS}
    out['sensor_latency'] = float(meas.get('sensor_latency', params.sensor_latency))
    out.update({n: float(v) for n, v in meas.items() if '@' in n})
    return out


# --------------------------------------------------------------------------- several takes
#: time [s] between two takes joined on one axis (more than any window, pad or local fit)
TAKE_GAP = 10.0
#: a take whose board yaw differs from the first take's by more than this (and less than
#: 180 deg minus it) is neither the same heading nor turned around [deg]
HEADING_TOLERANCE_DEG = 45.0


@dataclasses.dataclass(frozen=True)
class Take:
    """One take of a joint recording (:func:`join_takes`).

    t_lo, t_hi: its first and last sample on the joint time axis [s]; shift: added to its own
    relative times [s]; heading: +1 (the board walks along the mocap x axis as in the first
    take) or -1 (turned around: x channels mirrored into the board frame); yaw: the board's
    yaw in the mocap frame [rad] (nan: unknown); heading_from: 'yaw' (the mocap pose),
    'given' (set by the caller) or 'assumed' (+1, no usable orientation); source.
    """

    t_lo: float
    t_hi: float
    shift: float
    heading: int
    yaw: float
    heading_from: str
    source: str

    def as_dict(self) -> dict:
        """Plain dict (yaw in degrees)."""
        return {'source': self.source, 'heading': self.heading,
                'yaw_deg': math.degrees(self.yaw) if math.isfinite(self.yaw) else None,
                'heading_from': self.heading_from, 'span_s': [self.t_lo, self.t_hi],
                'duration_s': self.t_hi - self.t_lo}


def board_yaw(orientation: np.ndarray) -> float:
    """The board's yaw about z in the mocap frame [rad] from its pose quaternions (n, 4)
    (x, y, z, w): the circular mean over the valid ones (norm > 0.5); nan when none is."""
    q = np.asarray(orientation, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    ok = np.isfinite(norm) & (norm > 0.5)
    if not ok.any():
        return math.nan
    x, y, z, w = (q[ok] / norm[ok, None]).T
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(math.atan2(np.mean(np.sin(yaw)), np.mean(np.cos(yaw))))


def headings(yaws: Sequence[float], given: Sequence[int | None] | None = None
             ) -> list[tuple[int, str]]:
    """(heading, where from) per take: given (+1 / -1) where ``given`` says, else +1 for the
    same yaw as the first take with a yaw, -1 for one turned around (within
    HEADING_TOLERANCE_DEG); +1 'assumed' without a usable yaw. A take turned sideways:
    DataError (the board would walk across the x axis the model measures)."""
    given = list(given) if given is not None else [None] * len(yaws)
    ref = next((y for y in yaws if math.isfinite(y)), math.nan)
    out = []
    for k, (yaw, g) in enumerate(zip(yaws, given)):
        if g is not None:
            if g not in (1, -1):
                raise DataError(f'take {k}: heading must be +1 or -1, got {g!r}')
            out.append((int(g), 'given'))
            continue
        if not (math.isfinite(yaw) and math.isfinite(ref)):
            out.append((1, 'assumed'))
            continue
        d = math.degrees(math.atan2(math.sin(yaw - ref), math.cos(yaw - ref)))
        if abs(d) <= HEADING_TOLERANCE_DEG:
            out.append((1, 'yaw'))
        elif abs(d) >= 180.0 - HEADING_TOLERANCE_DEG:
            out.append((-1, 'yaw'))
        else:
            raise DataError(f"take {k}: the board yaw differs from the first take's by "
                            f'{d:.0f} deg: neither the same heading nor turned around (give '
                            'the heading explicitly)')
    return out


def join_takes(parts: Sequence[FitData], yaws: Sequence[float] | None = None,
               given: Sequence[int | None] | None = None) -> FitData:
    """Several takes of one board as one FitData: take k's times shifted to begin TAKE_GAP
    after take k-1 ends, its board and slider x mirrored (x -> -x) where its heading is -1
    (:func:`headings` from ``yaws``, the board yaw per take [rad], or ``given``), the command
    tables concatenated (all takes with one, or none), ``takes`` set (:class:`Take`)."""
    if not parts:
        raise DataError('join_takes: no take given')
    yaws = list(yaws) if yaws is not None else [math.nan] * len(parts)
    if len(yaws) != len(parts) or (given is not None and len(given) != len(parts)):
        raise DataError(f'join_takes: {len(parts)} takes but {len(yaws)} yaws / headings')
    with_cmd = [p.uu.size > 0 for p in parts]
    if any(with_cmd) and not all(with_cmd):
        raise DataError('join_takes: some takes have a torque command log and others do not: '
                        + ', '.join(p.source for p, c in zip(parts, with_cmd) if not c))
    head = headings(yaws, given)
    cols = {k: [] for k in ('tb', 'x1', 'ts', 'sx', 'sz', 'te', 'theta', 'tu', 'uu')}
    takes = []
    t_next = parts[0].t_start
    for k, (p, (h, frm)) in enumerate(zip(parts, head)):
        shift = t_next - p.t_start
        for name, values in (('tb', p.tb + shift), ('x1', h * p.x1), ('ts', p.ts + shift),
                             ('sx', h * p.sx), ('sz', p.sz), ('te', p.te + shift),
                             ('theta', p.theta), ('tu', p.tu + shift), ('uu', p.uu)):
            cols[name].append(np.asarray(values, dtype=float))
        takes.append(Take(float(p.t_start + shift), float(p.t_end + shift), float(shift), h,
                          float(yaws[k]), frm, p.source or f'take {k}'))
        t_next = p.t_end + shift + TAKE_GAP
    arr = {k: np.concatenate(v) for k, v in cols.items()}
    if arr['uu'].size:   # change points only
        keep = np.concatenate([[True], np.diff(arr['uu']) != 0])
        arr['tu'], arr['uu'] = arr['tu'][keep], arr['uu'][keep]
    return FitData(**arr, t_ref=parts[0].t_ref, source=' + '.join(t.source for t in takes),
                   takes=tuple(takes))


def take_index(data: FitData, t: float) -> int:
    """The take of ``data`` a time [s] belongs to (0 for a single recording)."""
    if len(data.takes) < 2:
        return 0
    mids = [0.5 * (a.t_hi + b.t_lo) for a, b in zip(data.takes[:-1], data.takes[1:])]
    return int(np.searchsorted(mids, t, side='right'))


def take_indices(data: FitData, t: np.ndarray) -> np.ndarray:
    """:func:`take_index` of every time in ``t`` [s] (int array)."""
    t = np.asarray(t, dtype=float)
    if len(data.takes) < 2:
        return np.zeros(t.shape, dtype=int)
    mids = [0.5 * (a.t_hi + b.t_lo) for a, b in zip(data.takes[:-1], data.takes[1:])]
    return np.searchsorted(mids, t, side='right')


def take_heading(data: FitData, t: float) -> int:
    """The heading (+1 / -1) of the take a time [s] belongs to."""
    return data.takes[take_index(data, t)].heading if data.takes else 1


def take_params(data: FitData, params: BoardParams, t: float) -> BoardParams:
    """The model parameters in the board frame of the take a time [s] belongs to: the floor
    slope turns with the floor (its sign flips with the heading), everything else is the
    board's own."""
    if params.floor_slope != 0.0 and take_heading(data, t) < 0:
        return params.replace(floor_slope=-params.floor_slope)
    return params


def take_measurement(meas: Mapping[str, float], k: int) -> Mapping[str, float]:
    """The measurement parameters of take k: its own offsets (``<offset>@<k>``, take 0's
    where absent), the shared sensor latency."""
    if k == 0:
        return meas
    out = dict(meas)
    for n in MEASUREMENT_PARAMS:
        out[n] = float(meas.get(f'{n}@{k}', meas[n]))
    return out


def take_offset_names(data: FitData) -> list[str]:
    """The per-take measurement offsets of ``data``'s later takes (``<offset>@<k>``)."""
    return [f'{n}@{k}' for k in range(1, len(data.takes)) for n in MEASUREMENT_PARAMS]


def take_spans(data: FitData) -> list[tuple[float, float]]:
    """(first, last) sample time [s] of each take in ``data`` (one span for one recording;
    a take without samples here is left out)."""
    stamps = np.concatenate([data.tb, data.ts, data.te])
    if len(data.takes) < 2:
        return [(float(stamps.min()), float(stamps.max()))]
    which = take_indices(data, stamps)
    return [(float(stamps[which == i].min()), float(stamps[which == i].max()))
            for i in range(len(data.takes)) if np.any(which == i)]


def torque_table(data: FitData, t0: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The data's command table (times from t0 [s], torque [N m]) for the simulator, None for
    a constant command (the simulator then holds ``params.torque``)."""
    if data.constant_torque or data.tu.size == 0:
        return None
    return (data.tu - t0, data.uu)


def model_state(y_w: np.ndarray, meas: Mapping[str, float]) -> np.ndarray:
    """Model state (x1, theta, v, omega, 0, 0) of a window state (x1 marker, theta encoder,
    v, omega): the encoder offset removed."""
    return np.array([y_w[0], y_w[1] - meas['encoder_offset'], y_w[2], y_w[3], 0.0, 0.0])


# --------------------------------------------------------------------------- priors
class Prior(NamedTuple):
    """Independent information besides the motion, as a residual (model(p) - value) / se."""

    name: str
    model: Callable[[BoardParams], float]
    value: float
    se: float

    def residual(self, params: BoardParams) -> float:
        """(model - measured) / se."""
        return (self.model(params) - self.value) / self.se


def priors(calibration: CalibrationResult | None,
           total_mass: float | tuple[float, float] | None,
           use_friction: bool = True) -> tuple[Prior, ...]:
    """The prior residual terms: from a pulley calibration its inertial mass and (with
    ``use_friction``) its friction force, as Eq. 21 would report them for takes of the model
    board (``CalibrationResult.model_estimate``); a weighed total mass M + m [kg] (or
    (value, se); default se 1e-4 of the value)."""
    out: list[Prior] = []
    if calibration is not None:
        # what Eq. 21 would report for takes of the model board: M + m + wheel_inertia and
        # mu (M + m) g cos(slope) + (M + m) g sin(slope), bent by viscous friction if any
        out.append(Prior('calibration inertial mass M + m + wheel_inertia',
                         lambda p: calibration.model_estimate(p)[0], calibration.inertial_mass,
                         max(calibration.inertial_mass_se, 1e-9)))
        if use_friction:
            out.append(Prior('calibration friction force mu (M + m) g cos(slope) + (M + m) g '
                             'sin(slope)',
                             lambda p: calibration.model_estimate(p)[1],
                             calibration.friction_force,
                             max(calibration.friction_force_se, 1e-9)))
    if total_mass is not None:
        if isinstance(total_mass, (tuple, list)):
            total, se = (float(v) for v in total_mass)
        else:
            total = float(total_mass)
            se = 1e-4 * total
        if not (math.isfinite(total) and total > 0 and math.isfinite(se) and se > 0):
            raise FitError(f'total mass must be > 0 kg with se > 0, got {total_mass!r}')
        out.append(Prior('weighed total mass M + m', lambda p: p.M + p.m, total, se))
    return tuple(out)


def prior_residual(terms: Sequence[Prior], params: BoardParams) -> np.ndarray:
    """The prior residuals at ``params`` (n_priors,)."""
    return np.array([t.residual(params) for t in terms], dtype=float)


# --------------------------------------------------------------------------- windows
def command_steps(tu: np.ndarray, uu: np.ndarray) -> list[float]:
    """Times [s] at which the command table (tu, uu) changes its value."""
    return [float(tu[i]) for i in range(1, len(tu)) if uu[i] != uu[i - 1]]


def window_edges(t_lo: float, t_hi: float, window: float, tu: np.ndarray, uu: np.ndarray,
                 settle: float = STEP_SETTLE, breaks: Sequence[float] = ()) -> np.ndarray:
    """Shooting window edges [s] over [t_lo, t_hi]: a window begins ``settle`` after each
    command step (:func:`command_steps`), and every span between steps is cut into equal
    windows no longer than 1.1 ``window``. ``breaks`` [s]: edges every window respects (the
    first and last samples of each take of a joint recording): the spans between them are
    cut so, each on its own.

    The torque transient of a step (the driver's back-EMF compensation catching up with the
    speed jump, a motor's electrical lag) is not in the model; across a window it leaves a
    crank phase offset for the rest of the window, while a window that starts after it
    takes the offset in its fitted initial state.
    """
    inner = sorted(b for b in breaks if t_lo < b < t_hi)
    if inner:
        bounds = [t_lo] + inner + [t_hi]
        parts = [window_edges(a, b, window, tu, uu, settle) for a, b in zip(bounds[:-1],
                                                                           bounds[1:])]
        return np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])
    cuts = [t_lo]
    for step in command_steps(tu, uu):
        t = step + settle
        if cuts[-1] + 0.25 * window < t < t_hi - 0.25 * window:
            cuts.append(t)
    cuts.append(t_hi)
    edges = [t_lo]
    for a, b in zip(cuts[:-1], cuts[1:]):
        k = max(1, math.ceil((b - a) / window - 0.1))
        edges.extend(np.linspace(a, b, k + 1)[1:])
    return np.asarray(edges)


@dataclasses.dataclass(frozen=True)
class Samples:
    """Sample indices of a span: board (data.tb), slider (data.ts), encoder (data.te)."""

    board: np.ndarray
    slider: np.ndarray
    encoder: np.ndarray

    @classmethod
    def between(cls, data: FitData, a: float, b: float) -> Samples:
        """The samples stamped in [a, b) [s]."""
        return cls(np.flatnonzero((data.tb >= a) & (data.tb < b)),
                   np.flatnonzero((data.ts >= a) & (data.ts < b)),
                   np.flatnonzero((data.te >= a) & (data.te < b)))

    @classmethod
    def after(cls, data: FitData, t0: float, tau: float, t_hi: float = math.inf) -> Samples:
        """The samples a free run from t0 [s] predicts: mocap samples whose stamp minus the
        latency tau [s] is after t0, encoder samples after t0 (stamps before t_hi [s] only).
        """
        return cls(np.flatnonzero((data.tb - tau > t0) & (data.tb < t_hi)),
                   np.flatnonzero((data.ts - tau > t0) & (data.ts < t_hi)),
                   np.flatnonzero((data.te > t0) & (data.te < t_hi)))

    @property
    def n_rows(self) -> int:
        """Residual rows: board, slider x and z, encoder."""
        return int(self.board.size + 2 * self.slider.size + self.encoder.size)


@dataclasses.dataclass(frozen=True)
class Window:
    """A shooting window: samples in [a, b) [s], simulated over [ws, we] [s]."""

    a: float
    b: float
    ws: float
    we: float
    samples: Samples

    @property
    def span(self) -> tuple[float, float, float, float]:
        """(ws, a, b, we) [s] (``FitResult.shooting``)."""
        return (self.ws, self.a, self.b, self.we)


def _local_poly(t: np.ndarray, y: np.ndarray, t0: float, half: float,
                after: float = -math.inf) -> tuple[float, float]:
    """Value and slope at t0 of a quadratic fitted to samples within t0 +- half (widened),
    using only samples from ``after`` on (a command step just before t0: the speed jumped)."""
    for h in (half, 2 * half, 4 * half, 8 * half):
        sel = (np.abs(t - t0) <= h) & (t >= after)
        if sel.sum() >= 5:
            c = np.polyfit(t[sel] - t0, y[sel], 2)
            return float(c[2]), float(c[1])
    i = int(np.argmin(np.abs(t - t0)))
    return float(y[i]), 0.0


def shooting_windows(data: FitData, window: float, pad: float
                     ) -> tuple[list[Window], np.ndarray]:
    """The shooting windows of ``data`` (window length [s], simulation pad [s] each side) and
    their initial states (nw, 4) estimated from the data (local quadratic fits at ws, after
    the last command step before ws only). Windows with fewer than 3 board or encoder
    samples are left out; none usable: FitError."""
    t_lo = min(data.tb[0], data.ts[0] if data.ts.size else data.tb[0], data.te[0])
    t_hi = max(data.tb[-1], data.te[-1]) + 1e-9
    breaks = [t for lo, hi in take_spans(data) for t in (lo, hi + 1e-9)] \
        if len(data.takes) > 1 else ()
    edges = window_edges(t_lo, t_hi, window, data.tu, data.uu, STEP_SETTLE, breaks)
    steps = command_steps(data.tu, data.uu)
    windows, states = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        s = Samples.between(data, a, b)
        if s.board.size < _MIN_SAMPLES or s.encoder.size < _MIN_SAMPLES:
            continue
        ws, we = a - pad, b + pad
        after = max((t for t in steps if t <= ws), default=-math.inf)
        x0, v0 = _local_poly(data.tb, data.x1, ws, _BOARD_HALF, after)
        th0, w0 = _local_poly(data.te, data.theta, ws, _ENCODER_HALF, after)
        windows.append(Window(float(a), float(b), float(ws), float(we), s))
        states.append([x0, th0, v0, w0])
    if not windows:
        raise FitError(f'{data.source}: no usable shooting window (too few samples)')
    return windows, np.array(states)


def windows_from_spans(data: FitData, spans: Iterable[Sequence[float]]) -> list[Window]:
    """Windows of ``FitResult.shooting`` ((ws, a, b, we) each) over ``data``."""
    out = []
    for ws, a, b, we in spans:
        out.append(Window(float(a), float(b), float(ws), float(we),
                          Samples.between(data, a, b)))
    return out


# --------------------------------------------------------------------------- prediction
#: model states kept per sample by ``with_states``: trajectory attribute names
STATE_FIELDS = ('x1', 'v', 'theta', 'omega', 'mode', 'normal')


@dataclasses.dataclass(frozen=True)
class SpanPrediction:
    """The model's prediction of the samples of one span.

    Per channel: t [s] (sample stamps), y (data), yhat (model); ref: the model board x [m] at
    the slider samples; states (``with_states``): per channel the model's x1 [m] (no marker
    offset), v [m/s], theta [rad], omega [rad/s], mode (dynamics codes), normal [N] at the
    simulated times of its samples (else empty).
    """

    t: dict[str, np.ndarray]
    y: dict[str, np.ndarray]
    yhat: dict[str, np.ndarray]
    ref: np.ndarray
    states: dict[str, dict[str, np.ndarray]]

    def residual(self, sigma: Mapping[str, float]) -> np.ndarray:
        """Whitened residual (yhat - y) / sigma, channels in CHANNELS order."""
        return np.concatenate([(self.yhat[c] - self.y[c]) / sigma[c] for c in CHANNELS])

    def traces(self) -> dict[str, ChannelTrace]:
        """ChannelTrace per channel (slider x relative to the model board)."""
        return {c: ChannelTrace(self.t[c], self.y[c], self.yhat[c],
                                self.ref if c == 'slider_x' else None) for c in CHANNELS}


def predict_span(data: FitData, params: BoardParams, meas: Mapping[str, float],
                 samples: Samples, t0: float, duration: float, y0: np.ndarray, rtol: float,
                 with_states: bool = False) -> SpanPrediction:
    """Simulate from model state y0 (6,) at t0 [s] for ``duration`` [s] and predict the
    ``samples`` (sample times clipped into the span). ``meas``: complete measurement
    parameters (:func:`measurement`); in a joint recording the take t0 belongs to gives the
    offsets and the floor slope's sign (:func:`take_measurement`, :func:`take_params`).
    Raises ModelError when the simulation fails."""
    if data.takes:
        meas = take_measurement(meas, take_index(data, t0))
        params = take_params(data, params, t0)
    tau = meas['sensor_latency']
    ib, is_, ie = samples.board, samples.slider, samples.encoder
    stamps = {'x1': data.tb[ib], 'slider_x': data.ts[is_], 'theta': data.te[ie]}
    stamps['slider_z'] = stamps['slider_x']
    tb = stamps['x1'] - tau - t0
    tsl = stamps['slider_x'] - tau - t0
    te = stamps['theta'] - t0
    t_all = np.clip(np.concatenate([tb, tsl, te]), 0.0, duration)
    order = np.argsort(t_all, kind='stable')
    tr = simulate(params, duration, t_out=t_all[order], torque=torque_table(data, t0),
                  interp='zoh', rtol=rtol, y0=y0)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    nb, ns = tb.size, tsl.size
    rows = {'x1': slice(0, nb), 'slider_x': slice(nb, nb + ns),
            'slider_z': slice(nb, nb + ns), 'theta': slice(nb + ns, nb + ns + te.size)}
    x1, x2, z2, th = tr.x1[inv], tr.x2[inv], tr.z2[inv], tr.theta[inv]
    yhat = {'x1': x1[rows['x1']],
            'slider_x': x2[rows['slider_x']] + meas['slider_offset_x'],
            'slider_z': z2[rows['slider_z']] + meas['slider_offset_z'],
            'theta': th[rows['theta']] + meas['encoder_offset']}
    values = {'x1': data.x1[ib], 'slider_x': data.sx[is_], 'slider_z': data.sz[is_],
              'theta': data.theta[ie]}
    states: dict[str, dict[str, np.ndarray]] = {}
    if with_states:
        traj = {k: getattr(tr, k)[inv] for k in STATE_FIELDS}
        states = {c: {k: v[rows[c]] for k, v in traj.items()} for c in CHANNELS}
    return SpanPrediction(t=stamps, y=values, yhat=yhat, ref=x1[rows['slider_x']],
                          states=states)


def predict_window(data: FitData, params: BoardParams, meas: Mapping[str, float], w: Window,
                   y_w: np.ndarray, rtol: float, with_states: bool = False) -> SpanPrediction:
    """One shooting window from its state y_w (x1 marker, theta encoder, v, omega) at ws."""
    return predict_span(data, params, meas, w.samples, w.ws, w.we - w.ws,
                        model_state(y_w, meas), rtol, with_states)


@dataclasses.dataclass(frozen=True)
class Layout:
    """What each row of a residual vector is: channel code (index into CHANNELS, PRIOR,
    STATE_PRIOR), window index (-1 for prior rows) and sample time [s] (NaN for priors)."""

    channel: np.ndarray
    window: np.ndarray
    t: np.ndarray

    @property
    def n(self) -> int:
        """Number of rows."""
        return int(self.channel.size)

    def rows(self, channel: str) -> np.ndarray:
        """Boolean mask of a channel's rows."""
        return self.channel == CHANNELS.index(channel)

    def without_state_priors(self) -> Layout:
        """The data and prior rows only."""
        keep = self.channel != STATE_PRIOR
        return Layout(self.channel[keep], self.window[keep], self.t[keep])

    @classmethod
    def of(cls, times: Sequence[Mapping[str, np.ndarray]], n_priors: int,
           n_state_priors: int = 0) -> Layout:
        """The layout of the sample times of each window (channel -> stamps [s]), then
        ``n_priors`` prior rows and ``n_state_priors`` state prior rows (window-major)."""
        ch, win, t = [], [], []
        for k, tk in enumerate(times):
            for i, c in enumerate(CHANNELS):
                n = tk[c].size
                ch.append(np.full(n, i))
                win.append(np.full(n, k))
                t.append(tk[c])
        ch.append(np.full(n_priors, PRIOR))
        win.append(np.full(n_priors, -1))
        t.append(np.full(n_priors, np.nan))
        nw = n_state_priors // len(STATE_NAMES)
        ch.append(np.full(n_state_priors, STATE_PRIOR))
        win.append(np.repeat(np.arange(nw), len(STATE_NAMES)))
        t.append(np.full(n_state_priors, np.nan))
        return cls(np.concatenate(ch).astype(int), np.concatenate(win).astype(int),
                   np.concatenate(t).astype(float))

    @classmethod
    def of_windows(cls, data: FitData, windows: Sequence[Window], n_priors: int,
                   n_state_priors: int = 0) -> Layout:
        """The layout of the fit's residual over ``windows``."""
        times = [{'x1': data.tb[w.samples.board], 'slider_x': data.ts[w.samples.slider],
                  'slider_z': data.ts[w.samples.slider], 'theta': data.te[w.samples.encoder]}
                 for w in windows]
        return cls.of(times, n_priors, n_state_priors)


@dataclasses.dataclass(frozen=True)
class Prediction:
    """The model's prediction of every window's samples.

    spans: the SpanPrediction of each window (window order); per channel, all windows
    concatenated: t [s], y (data), yhat (model), window index, states (``with_states``: per
    channel x1, v, theta, omega, mode, normal; else empty).
    """

    spans: tuple[SpanPrediction, ...]
    t: dict[str, np.ndarray]
    y: dict[str, np.ndarray]
    yhat: dict[str, np.ndarray]
    window: dict[str, np.ndarray]
    states: dict[str, dict[str, np.ndarray]]

    @classmethod
    def join(cls, spans: Sequence[SpanPrediction], with_states: bool = False) -> Prediction:
        """Concatenate window predictions."""
        def cat(parts, dtype=float):
            return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)
        states = {}
        if with_states:
            states = {c: {k: cat([sp.states[c][k] for sp in spans]) for k in STATE_FIELDS}
                      for c in CHANNELS}
        return cls(tuple(spans), t={c: cat([sp.t[c] for sp in spans]) for c in CHANNELS},
                   y={c: cat([sp.y[c] for sp in spans]) for c in CHANNELS},
                   yhat={c: cat([sp.yhat[c] for sp in spans]) for c in CHANNELS},
                   window={c: cat([np.full(sp.t[c].size, k) for k, sp in enumerate(spans)], int)
                           for c in CHANNELS}, states=states)

    def residual(self, sigma: Mapping[str, float]) -> np.ndarray:
        """Whitened data residual in the :class:`Layout` order (window-major)."""
        parts = [sp.residual(sigma) for sp in self.spans]
        return np.concatenate(parts) if parts else np.zeros(0)

    def layout(self, n_priors: int = 0) -> Layout:
        """Layout of the data residual followed by ``n_priors`` prior rows."""
        return Layout.of([sp.t for sp in self.spans], n_priors)


def predict_windows(data: FitData, params: BoardParams, windows: Sequence[Window],
                    states: np.ndarray, meas: Mapping[str, float] | None = None, *,
                    rtol: float = 1e-9, with_states: bool = False,
                    mapper: Callable | None = None) -> Prediction:
    """Simulate every window from its state (nw, 4) and predict its samples.

    ``meas``: measurement parameters (completed by :func:`measurement`); ``mapper``: a
    ``map``-like callable (e.g. ``ThreadPoolExecutor.map``) to run the windows in parallel.
    A window that cannot be simulated: FitError naming it.
    """
    full = measurement(meas, params)

    def one(k: int) -> SpanPrediction:
        w = windows[k]
        try:
            return predict_window(data, params, full, w, states[k], rtol, with_states)
        except ModelError as err:
            raise FitError(f'window {k} [{w.ws:.3f}, {w.we:.3f}] s: simulation failed: '
                           f'{err}') from err
    spans = list((mapper or map)(one, range(len(windows))))
    return Prediction.join(spans, with_states)


def residual(pred: Prediction, sigma: Mapping[str, float], params: BoardParams,
             terms: Sequence[Prior]) -> np.ndarray:
    """Whitened residual vector: the data rows (:meth:`Prediction.residual`), then the priors."""
    return np.concatenate([pred.residual(sigma), prior_residual(terms, params)])


def free_run(data: FitData, params: BoardParams, meas: Mapping[str, float], t0: float,
             y0: np.ndarray, rtol: float, t_hi: float = math.inf) -> dict[str, ChannelTrace]:
    """Free-run simulation from model state y0 (6,) at t0 [s] over the samples of ``data``
    after t0 (and before t_hi [s]): one ChannelTrace per channel. No samples: FitError."""
    full = measurement(meas, params)
    samples = Samples.after(data, t0, full['sensor_latency'], t_hi)
    tau = full['sensor_latency']
    t_rel = np.concatenate([data.tb[samples.board] - tau - t0,
                            data.ts[samples.slider] - tau - t0, data.te[samples.encoder] - t0])
    if t_rel.size == 0:
        raise FitError('predict: no samples after the start time')
    duration = float(t_rel.max()) + 1e-9
    return predict_span(data, params, full, samples, t0, duration, y0, rtol).traces()
