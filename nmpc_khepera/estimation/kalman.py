"""Kalman filters on the pose (x, y, θ): ``update(t, measurement | None, command) -> Estimate``.

* :class:`PoseEkf`: an extended Kalman filter whose prediction is the exact
  unicycle step (the CasADi arcs map and its Jacobian) from the applied (v, ω)
  over the elapsed time, with angle-wrapped residuals, Mahalanobis gating of
  outliers, prediction-only steps on missing frames, and a ``stale`` flag
  after ``stale_after`` seconds without an accepted measurement. By default a
  whole step (predict, gated update, reacquisition) is one generated CasADi
  function (:func:`ekf_functions`) called through
  :class:`~nmpc_khepera.fastcall.FastFunction`; ``PoseEkf(generated=False)``
  runs the numpy reference implementation, which the tests compare it with.
* :class:`LinearKf`: the thesis's plain linear filter, a random walk per
  coordinate that ignores the inputs. The loop and ``run`` use the EKF; this
  one is for scripts (same ``update``), and no command selects it.

The heading estimate is kept continuous (not wrapped), so it never jumps by 2π.
"""

from __future__ import annotations

import abc
import time
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..command import Command
from ..fastcall import FastFunction
from ..model import AXLE_LENGTH_M, SPEED_UNIT_M_S, Discretisation, DynamicModel, Motors, UnicycleModel, wrap_angle

#: χ² quantile with 3 degrees of freedom at 99.9 %: innovations beyond it are outliers.
GATE_3DOF_999 = 16.266


@dataclass(frozen=True)
class KalmanSettings:
    """Noise levels (standard deviations) and gating of the pose filters.

    Parameters
    ----------
    position_sigma, heading_sigma : float
        Measurement noise, m and rad.
    speed_sigma, turn_sigma : float
        Process noise on the applied v (m/s) and ω (rad/s): input noise.
    drift_sigma : float
        Extra random walk of the position, m/√s (slip, unmodelled motion).
    gate : float
        Mahalanobis-squared threshold; 0 disables gating.
    stale_after : float
        Seconds without an accepted measurement after which the estimate is stale.
    reacquire_after : int
        Consecutive gated-out measurements after which the filter restarts
        from the measurement: the prediction, not the camera, has gone astray.
    history_s : float
        How far back, s, a late measurement can still be fused at its capture time
        (``update(..., captured_at=...)``); at most 200 updates are kept.
    """

    position_sigma: float = 0.5e-3
    heading_sigma: float = 0.02
    speed_sigma: float = 0.005
    turn_sigma: float = 0.05
    drift_sigma: float = 0.002
    gate: float = GATE_3DOF_999
    stale_after: float = 0.5
    reacquire_after: int = 5
    history_s: float = 1.0

    @property
    def R(self) -> np.ndarray:
        """Measurement covariance."""
        return np.diag([self.position_sigma**2, self.position_sigma**2, self.heading_sigma**2])


@dataclass(frozen=True)
class Estimate:
    """A filtered pose, its covariance, and what the last update did."""

    pose: np.ndarray
    covariance: np.ndarray
    stale: bool
    accepted: bool  # the measurement of this update was used
    rejected: bool  # a measurement arrived and was gated out


class _Past(NamedTuple):
    """The filter at time ``t`` (its pose and covariance) and the motion it made from then to the next entry."""

    t: float
    pose: np.ndarray
    P: np.ndarray
    motion: Command | None


class _Noise(NamedTuple):
    """The settings' covariance matrices, made once: R, the input noise Qu and the drift per second."""

    settings: KalmanSettings
    R: np.ndarray
    Qu: np.ndarray
    drift: np.ndarray


_EYE3 = np.eye(3)


class _PoseFilter(abc.ABC):
    #: The most entries of the history kept for late measurements (besides its ``history_s`` span).
    HISTORY_ENTRIES = 200

    def __init__(self, settings: KalmanSettings | None = None) -> None:
        self.settings = settings or KalmanSettings()
        self.pose: np.ndarray | None = None
        self.P = np.eye(3)
        self._t: float | None = None
        self._t_measured: float | None = None  # the capture time of the last accepted measurement
        self._rejections = 0
        self._history: deque[_Past] = deque(maxlen=self.HISTORY_ENTRIES)
        self.too_old = 0  # measurements dropped: older than the history or than the last one fused
        self._matrices: _Noise | None = None

    def _noise(self) -> _Noise:
        """The covariance matrices of :attr:`settings` (remade when the settings are replaced)."""
        matrices = self._matrices
        if matrices is None or matrices.settings is not self.settings:
            s = self.settings
            matrices = self._matrices = _Noise(s, s.R, np.diag([s.speed_sigma**2, s.turn_sigma**2]),
                                               np.diag([s.drift_sigma**2, s.drift_sigma**2, 0.0]))
        return matrices

    def reset(self, pose=None, covariance=None) -> None:
        """Start from ``pose`` (or from the first measurement when None)."""
        self.pose = None if pose is None else np.asarray(pose, dtype=float).copy()
        self.P = np.eye(3) * 1e-4 if covariance is None else np.asarray(covariance, dtype=float)
        self._t = self._t_measured = None
        self._history.clear()

    @abc.abstractmethod
    def predict(self, command: Command | None, dt: float) -> None:
        """Propagate the pose and covariance over ``dt`` seconds with the applied command."""

    def update(self, t: float, measurement, command: Command | None = None,
               captured_at: float | None = None) -> Estimate | None:
        """Predict to time t with the applied command, then correct with ``measurement`` (or not).

        ``measurement`` is a pose (x, y, θ), as a detector's ``Measurement.pose``, or None
        (a missing frame); ``command`` is the motion over [previous t, t]. Returns None until
        the first measurement arrives.

        ``captured_at`` (on the clock of ``t``) is when the measured frame was taken; None means
        ``t``. A measurement taken earlier is fused at its capture time: the filter goes back
        through its history (the poses, covariances and motions of the last ``history_s``
        seconds), corrects there and predicts forward again with the motions recorded since.
        One older than the history, or than the last accepted measurement's capture time, is
        dropped and counted in :attr:`too_old`. ``stale`` counts from the capture time of the
        last accepted measurement.
        """
        z = None if measurement is None else np.asarray(measurement, dtype=float)
        if z is not None and not np.isfinite(z).all():  # the method: np.all's dispatch costs µs per call
            z = None
        late = captured_at if z is not None and captured_at is not None and captured_at < t else None
        if self.pose is None:
            if z is None:
                return None
            if late is not None:
                return self._start_late(t, z, command, late)
            self.pose, self._t = z.copy(), t
            self.P = self.settings.R.copy()
            self._t_measured = t
            return Estimate(self.pose.copy(), self.P.copy(), False, True, False)
        previous = self._t if self._t is not None else t
        self._remember(previous, command, t)
        accepted = rejected = False
        if late is not None and z is not None:
            accepted, rejected = self._fuse_late(t, z, late)
        elif z is None:
            self.predict(command, max(t - previous, 0.0))
            self._t = t
        else:
            accepted, rejected = self._predict_correct(command, max(t - previous, 0.0), z, t)
            self._t = t
        stale = self._t_measured is None or t - self._t_measured > self.settings.stale_after
        return Estimate(self.pose.copy(), self.P.copy(), stale, accepted, rejected)

    def _predict_correct(self, command: Command | None, dt: float, z: np.ndarray, at: float) -> tuple[bool, bool]:
        """Predict over ``dt`` with ``command``, then correct with ``z`` taken at ``at``: (accepted, rejected)."""
        self.predict(command, dt)
        return self._correct(z, at)

    def _correct(self, z: np.ndarray, at: float) -> tuple[bool, bool]:
        """Correct the pose with ``z`` taken at ``at`` (gated, innovation wrapped): (accepted, rejected)."""
        assert self.pose is not None
        accepted = rejected = False
        innovation = z - self.pose
        innovation[2] = wrap_angle(innovation[2])
        S_inv = np.linalg.inv(self.P + self._noise().R)
        distance = float(innovation @ S_inv @ innovation)
        if self.settings.gate and distance > self.settings.gate:
            rejected = True
            self._rejections += 1
            if self._rejections >= self.settings.reacquire_after:
                self.pose, self.P = z.copy(), self.settings.R.copy()
                self._rejections, rejected, accepted = 0, False, True
                self._t_measured = at
        else:
            self._rejections = 0
            K = self.P @ S_inv
            self.pose = self.pose + K @ innovation
            self.P = (_EYE3 - K) @ self.P
            self.P = (self.P + self.P.T) / 2
            accepted = True
            self._t_measured = at
        return accepted, rejected

    def _remember(self, since: float, motion: Command | None, now: float) -> None:
        """Record the filter at ``since`` with the motion over [since, now]; forget what is older than the span."""
        assert self.pose is not None
        history = self._history
        history.append(_Past(since, self.pose.copy(), self.P.copy(), motion))
        oldest = now - self.settings.history_s
        while len(history) > 1 and history[0].t < oldest:
            history.popleft()

    def _start_late(self, t: float, z: np.ndarray, command: Command | None, captured_at: float) -> Estimate:
        """The first measurement, taken at ``captured_at``: start there and predict to ``t`` with ``command``."""
        self.pose, self.P, self._t_measured = z.copy(), self.settings.R.copy(), captured_at
        self._history.append(_Past(captured_at, self.pose.copy(), self.P.copy(), command))
        self.predict(command, t - captured_at)
        self._t = t
        stale = t - captured_at > self.settings.stale_after
        return Estimate(self.pose.copy(), self.P.copy(), stale, True, False)

    def _fuse_late(self, t: float, z: np.ndarray, captured_at: float) -> tuple[bool, bool]:
        """Go back to ``captured_at``, correct with ``z`` there, predict forward to ``t``: (accepted, rejected).

        The history's last entry is the filter at the previous update with the motion up to ``t``.
        """
        history = self._history
        index = len(history) - 1
        while index >= 0 and history[index].t > captured_at:
            index -= 1
        too_old = index < 0 or (self._t_measured is not None and captured_at < self._t_measured)
        if too_old:
            # Dropped: a prediction-only step from the previous update.
            base = history[-1]
            self.too_old += 1
            self.predict(base.motion, max(t - base.t, 0.0))
            self._t = t
            return False, False
        later = [history.pop() for _ in range(len(history) - 1 - index)][::-1]
        base = history.pop()
        self.pose, self.P = base.pose.copy(), base.P.copy()
        accepted, rejected = self._predict_correct(base.motion, captured_at - base.t, z, captured_at)
        if captured_at > base.t:
            history.append(base)
        history.append(_Past(captured_at, self.pose.copy(), self.P.copy(), base.motion))
        since, motion = captured_at, base.motion
        for past in later:  # re-predict through the recorded motions, rewriting the history on the way
            self.predict(motion, past.t - since)
            history.append(_Past(past.t, self.pose.copy(), self.P.copy(), past.motion))
            since, motion = past.t, past.motion
        self.predict(motion, t - since)
        self._t = t
        return accepted, rejected


class MotorPrediction:
    """What the wheels did over the last sample, predicted from the commands with the motor model.

    The filters predict with the robot's motion; a lagging motor does not do
    what was asked within the sample (a 30 … 100 ms lag against a 120 ms
    sample), and a filter that believes the command gates good frames out.
    ``motion(command, dt)`` returns the (v, ω) that covers the same wheel
    travel as the motors' exact step (:class:`~nmpc_khepera.model.DynamicModel`).
    Wheel PI loops make the wheels follow the request instead (``wheel_pi=True``).
    """

    def __init__(self, motors: Motors, axle_length: float = AXLE_LENGTH_M, wheel_pi: bool = False) -> None:
        self._model = UnicycleModel(axle_length)
        self._steps = FastFunction(DynamicModel(motors, axle_length).wheel_steps)
        self.wheels = np.zeros(2)
        self.wheel_pi = wheel_pi

    def motion(self, command: Command, dt: float) -> Command:
        """The mean (v, ω) over ``dt`` s of the wheels under ``command``; advances the wheel speeds.

        With the wheel PI loops closed (``wheel_pi``) the wheels follow the request: it is the motion.
        """
        if dt <= 0:
            return Command.stop()
        if self.wheel_pi:
            return Command(command.v, command.omega)
        units = self._model.wheel_speeds(command.v, command.omega)[0] / SPEED_UNIT_M_S
        wheels, travel = self._steps(self.wheels, units, dt)
        self.wheels = wheels.copy()
        left, right = travel / dt
        return Command((left + right) / 2, (right - left) / self._model.axle_length)


#: Where each entry of a 3 × 3 symmetric matrix sits in its packed upper triangle (CasADi's column-major order).
_UNPACK = np.array([[0, 1, 3], [1, 2, 4], [3, 4, 5]])


def _wrap_sx(angle: ca.SX) -> ca.SX:
    """:func:`~nmpc_khepera.model.wrap_angle` in CasADi: numpy's ``mod`` is C's ``fmod`` moved to [0, 2π)."""
    remainder = ca.fmod(angle + np.pi, 2 * np.pi)
    wrapped = ca.if_else(remainder < 0, remainder + 2 * np.pi, remainder) - np.pi
    return ca.if_else(wrapped == -np.pi, np.pi, wrapped)


def _inverse_3x3(M: ca.SX) -> ca.SX:
    """The inverse of a 3 × 3 matrix by cofactors: a fixed expression, no pivoting to generate."""
    cofactors = ca.SX(3, 3)
    for i in range(3):
        for j in range(3):
            rows, cols = [r for r in range(3) if r != i], [c for c in range(3) if c != j]
            minor = M[rows[0], cols[0]] * M[rows[1], cols[1]] - M[rows[0], cols[1]] * M[rows[1], cols[0]]
            cofactors[i, j] = (-1) ** (i + j) * minor
    determinant = M[0, 0] * cofactors[0, 0] + M[0, 1] * cofactors[0, 1] + M[0, 2] * cofactors[0, 2]
    return cofactors.T / determinant


def _packed(P: ca.SX) -> ca.SX:
    """The upper triangle of ``P``, column by column: the six numbers of a symmetric 3 × 3 matrix."""
    return ca.vertcat(P[0, 0], P[0, 1], P[1, 1], P[0, 2], P[1, 2], P[2, 2])


@lru_cache(maxsize=16)
def ekf_functions(settings: KalmanSettings, axle_length: float = AXLE_LENGTH_M) -> tuple[ca.Function, ca.Function]:
    """The EKF's prediction and whole step as CasADi SX functions, built once per settings.

    Parameters
    ----------
    settings : KalmanSettings
        Noise levels and gating, baked into the functions as constants.
    axle_length : float
        Of the :class:`~nmpc_khepera.model.UnicycleModel` whose arcs step predicts.

    Returns
    -------
    predict : casadi.Function
        ``predict(x, P, (v, ω, h)) -> (x⁺, P⁺ packed)``: :meth:`PoseEkf.predict`'s arithmetic over
        ``h`` s with the input (v, ω), the pose and covariance unchanged when ``h <= 0``.
    step : casadi.Function
        ``step(x, P, z, (v, ω, h, rejections)) -> (x⁺, P⁺ packed, flags)``: the prediction, then the
        update with ``z`` as :meth:`_PoseFilter._correct` does it: heading innovation wrapped to
        (−π, π], Mahalanobis gate, and after ``reacquire_after`` consecutive gated measurements a
        restart from ``z`` with covariance R. ``flags`` = (accepted, rejected, rejections after
        this step), as 0/1 and a count.

    Notes
    -----
    ``P`` goes in as a full 3 × 3 matrix (what the filter holds, whatever the caller set) and
    comes out packed, as its upper triangle column by column (``P⁺[i, j]`` for i ≤ j): the
    result is symmetric by construction. The scalars share one input, as each input costs a
    numpy conversion per call (:class:`~nmpc_khepera.fastcall.FastFunction`). Both branches of
    every ``if_else`` are evaluated (SX has no jumps), which costs nothing at this size.
    """
    model = UnicycleModel(axle_length)
    x, P, z, w = ca.SX.sym("x", 3), ca.SX.sym("P", 3, 3), ca.SX.sym("z", 3), ca.SX.sym("w", 4)
    u, h, rejections = w[:2], w[2], w[3]
    A, B = model.jacobians(Discretisation.ARCS)(x, u, h)
    Qu = ca.diag(ca.DM([settings.speed_sigma**2, settings.turn_sigma**2]))
    drift = ca.diag(ca.DM([settings.drift_sigma**2, settings.drift_sigma**2, 0.0]))
    moves = h > 0  # the Python filter skips a step of no (or negative) duration
    x_pred = ca.if_else(moves, model.step(Discretisation.ARCS)(x, u, h), x)
    P_pred = ca.if_else(moves, ca.mtimes([A, P, A.T]) + ca.mtimes([B, Qu, B.T]) + drift * h, P)
    predict = ca.Function("ekf_predict", [x, P, w[:3]], [x_pred, _packed(P_pred)],
                          ["x", "P", "motion"], ["x_next", "P_next"])

    R = ca.DM(settings.R)
    innovation = ca.vertcat(z[0] - x_pred[0], z[1] - x_pred[1], _wrap_sx(z[2] - x_pred[2]))
    S_inv = _inverse_3x3(P_pred + R)
    distance = ca.dot(innovation, ca.mtimes(S_inv, innovation))
    gated = distance > settings.gate if settings.gate else ca.SX(0)  # gate = 0 disables gating
    reacquire = ca.logic_and(gated, rejections + 1 >= settings.reacquire_after)
    K = ca.mtimes(P_pred, S_inv)
    P_fused = ca.mtimes(ca.DM.eye(3) - K, P_pred)
    P_fused = (P_fused + P_fused.T) / 2
    x_next = ca.if_else(gated, ca.if_else(reacquire, z, x_pred), x_pred + ca.mtimes(K, innovation))
    P_next = ca.if_else(gated, ca.if_else(reacquire, R, P_pred), P_fused)
    rejected = ca.logic_and(gated, ca.logic_not(reacquire))
    flags = ca.vertcat(ca.logic_not(rejected), rejected, ca.if_else(rejected, rejections + 1, 0))
    step = ca.Function("ekf_step", [x, P, z, w], [x_next, _packed(P_next), flags],
                       ["x", "P", "z", "motion"], ["x_next", "P_next", "flags"])
    return predict, step


class _Generated(NamedTuple):
    """The generated functions of one settings object, each bound to its own buffers."""

    settings: KalmanSettings
    predict: FastFunction
    step: FastFunction


class PoseEkf(_PoseFilter):
    """Extended Kalman filter with the unicycle's exact (arcs) prediction.

    Parameters
    ----------
    settings : KalmanSettings, optional
        Noise levels, gating and history.
    axle_length : float
        Of the unicycle model (the arcs step does not depend on it).
    generated : bool
        True (the default): each step is one call of the generated CasADi function of
        :func:`ekf_functions` (predict and gated update together, or the prediction alone on a
        missing frame). False: the numpy reference implementation (two generated calls for the
        step and its Jacobians, the update in numpy), kept to check the generated one against.
        The two agree to rounding (about 1e-16 relative), not bit for bit.

    Notes
    -----
    A late measurement (``update(..., captured_at=...)``) takes the same path either way: the
    rewind through the history is Python, and each piece of motion on it is one call of the
    chosen implementation (the step at the capture time, predictions through the recorded
    motions after it). The generated functions are rebuilt when :attr:`settings` is replaced.

    Where the reference raises ``LinAlgError`` on a singular innovation covariance, the
    generated step returns non-finite numbers (it cannot raise); neither happens with a
    positive-definite R.
    """

    def __init__(self, settings: KalmanSettings | None = None, axle_length: float = AXLE_LENGTH_M,
                 generated: bool = True) -> None:
        super().__init__(settings)
        self.axle_length = axle_length
        self.generated = generated
        self._generated: _Generated | None = None
        self._motion = np.zeros(4)  # (v, ω, dt, rejections): filled in place, cheaper than a new array per call
        self._motion_only = self._motion[:3]  # the prediction's input: a view of it
        if not generated:
            model = UnicycleModel(axle_length)
            self._step = FastFunction(model.step(Discretisation.ARCS))
            x, u, h = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("h")
            A, B = model.jacobians(Discretisation.ARCS)(x, u, h)
            self._jacobians = FastFunction(ca.Function("ekf_jacobians", [x, u, h], [ca.densify(A), ca.densify(B)]))

    def _functions(self) -> _Generated:
        """The generated functions for :attr:`settings`, bound to this filter's buffers."""
        functions = self._generated
        if functions is None or functions.settings is not self.settings:
            predict, step = ekf_functions(self.settings, self.axle_length)
            functions = self._generated = _Generated(self.settings, FastFunction(predict), FastFunction(step))
        return functions

    def _set_motion(self, command: Command | None, dt: float) -> np.ndarray:
        """The generated functions' (v, ω, dt, …) input, written in place."""
        motion = self._motion
        if command is None:
            motion[0] = motion[1] = 0.0
        else:
            motion[0], motion[1] = command.v, command.omega
        motion[2] = dt
        return motion

    def predict(self, command: Command | None, dt: float) -> None:
        """Propagate the pose and covariance over ``dt`` with the exact unicycle step and its Jacobians."""
        if dt <= 0:
            return
        if self.generated:
            self._set_motion(command, dt)
            pose, packed = self._functions().predict(self.pose, self.P, self._motion_only)
            self.pose, self.P = pose.copy(), packed[_UNPACK]
            return
        u = np.zeros(2) if command is None else np.array([command.v, command.omega])
        A, B = (m.reshape(3, -1, order="F").copy() for m in self._jacobians(self.pose, u, dt))
        self.pose = self._step(self.pose, u, dt)[0].copy()
        noise = self._noise()
        self.P = A @ self.P @ A.T + B @ noise.Qu @ B.T + noise.drift * dt

    def _predict_correct(self, command: Command | None, dt: float, z: np.ndarray, at: float) -> tuple[bool, bool]:
        """Predict and correct in one call of the generated step (the reference when not :attr:`generated`)."""
        if not self.generated:
            return super()._predict_correct(command, dt, z, at)
        motion = self._set_motion(command, dt)
        motion[3] = self._rejections
        pose, packed, flags = self._functions().step(self.pose, self.P, z, motion)
        self.pose, self.P = pose.copy(), packed[_UNPACK]
        accepted, rejected, rejections = flags.tolist()
        self._rejections = int(rejections)
        if accepted:
            self._t_measured = at
        return bool(accepted), bool(rejected)


class LinearKf(_PoseFilter):
    """The thesis's linear filter: each coordinate a random walk, the inputs ignored."""

    def predict(self, command: Command | None, dt: float) -> None:
        """Grow the covariance of each coordinate's random walk over ``dt``; the inputs are ignored."""
        s = self.settings
        rate = max(s.speed_sigma, s.drift_sigma)
        self.P = self.P + np.diag([rate**2, rate**2, s.turn_sigma**2]) * max(dt, 0.0)


def time_steps(steps: int = 10000, dt: float = 0.01, lag: float | None = None) -> dict[str, np.ndarray]:
    """Wall time, s, of each ``update`` of the reference and the generated EKF, run in lock-step.

    The drive of ``benchmarks/vision.py``'s EKF rows: a 0.1 m radius arc at (0.1 m/s, 1 rad/s), a
    noisy measurement every ``dt`` s, taken ``lag`` s before the update (fused at its capture
    time) or, when None, at it. Both filters see the same measurements and the same load.

    Parameters
    ----------
    steps : int
        Updates per filter.
    dt : float
        The sample, s.
    lag : float, optional
        How old each measurement is when it arrives, s; None: taken at the update.

    Returns
    -------
    dict
        ``{"python": times, "generated": times}``, one entry per step.
    """
    command = Command(0.1, 1.0)
    filters = {"python": PoseEkf(generated=False), "generated": PoseEkf()}
    times = {name: np.empty(steps) for name in filters}
    rng = np.random.default_rng(0)
    for ekf in filters.values():
        ekf.update(0.0, np.zeros(3))
    for k in range(1, steps + 1):
        t = k * dt
        seen = t - (lag or 0.0)
        z = np.array([0.1 * np.sin(seen), 0.1 * (1 - np.cos(seen)), seen]) + rng.normal(0, [5e-4, 5e-4, 0.02])
        for name, ekf in filters.items():
            started = time.perf_counter()
            ekf.update(t, z, command, captured_at=None if lag is None else seen)
            times[name][k - 1] = time.perf_counter() - started
    return times


def heading_continuity(headings) -> float:
    """The largest step between consecutive headings, rad (2π jumps would show here)."""
    headings = np.asarray(headings, dtype=float)
    return float(np.max(np.abs(np.diff(headings)))) if headings.size > 1 else 0.0


__all__ = ["Estimate", "KalmanSettings", "LinearKf", "PoseEkf", "ekf_functions", "heading_continuity"]
