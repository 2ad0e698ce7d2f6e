"""The closed loop, one engine for simulated and wall-clock time (:func:`drive`).

Data flow one way: Problem → Controller → plant side → sensing → Controller.
Each sample:

1. the sensing (:class:`~nmpc_khepera.sensing.Sensing`) gives the pose
   estimate: the EKF's from the newest measurement, or the truth without a camera;
2. the controller's ``feedback`` gives the command (the time-critical phase);
3. the plant side puts the command's first integer wheel speeds on the
   wheels at once (:meth:`PlantSide.send`);
4. the controller's ``prepare`` readies the next sample while the robot moves;
5. the plant side finishes the sample (:meth:`PlantSide.complete`: the rest of
   the dithering or the wheel PI, and in real time the wait to the next tick),
   and the sensing is told the wheel speeds actually sent.

The plant side is the ideal plant or the twin in simulated time
(:class:`SimulatedSide`, here), or a serial link to a robot, emulated or
real, in wall-clock time (:class:`~nmpc_khepera.hardware.realtime.RobotSide`).
A command that is not finite is never sent: the loop logs it and stops the
robot for that sample (status ``fallback``); without a recent measurement
the robot is stopped (``stopped``).

Every sample records, besides the contract's columns, the phase times
(:data:`~nmpc_khepera.trajectory.TIMING_COLUMNS`): frame age, detector,
estimator, feedback, prepare, serial exchange, and the latency from taking
the measurement to the command's last byte written.

A controller with continuous internal dynamics (``continuous`` true, the
EBCUF observer) is integrated together with the plant instead, by an
adaptive Runge–Kutta method; the trajectory then samples that solution.
"""

from __future__ import annotations

import logging
import time
import typing
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
from scipy.integrate import solve_ivp

from .command import Command, Status
from .controllers import make_controller
from .divergence import DivergenceWatch
from .errors import ProblemError
from .interfaces import Controller, MeasuringPlant, Plant
from .interrupts import interrupt_checkpoints
from .model import UnicycleModel
from .plant import Applied, make_plant
from .problem import Problem
from .problem import TwinCamera as TwinCameraKind
from .sensing import Sensing, TwinCamera, synthetic_sensing
from .trajectory import TIMING_COLUMNS, Trajectory

log = logging.getLogger(__name__)

#: Called as progress(k, N) after each sample.
Progress = Callable[[int, int], None]


class PlantSide(Protocol):
    """What the loop drives, on its clock: a simulated plant, or a robot over a serial link."""

    def reset(self, x0) -> None:
        """Place the robot at ``x0`` (simulated) or take it as it stands (a robot), before the first sample."""
        ...

    def start_sample(self, k: int) -> float:
        """Wait for sample ``k`` to start; its time on the side's clock (the sensing's ``now``)."""
        ...

    def truth(self) -> np.ndarray | None:
        """The true pose now, or None where nobody knows it (a real robot)."""
        ...

    def send(self, command: Command, dt: float) -> float:
        """Put the command's first wheel speeds on the wheels; when its last byte went out (``time.monotonic``)."""
        ...

    def complete(self) -> Applied:
        """Finish the sample; the pose at its end (NaN where unknown) and the mean wheel speeds sent, m/s."""
        ...

    @property
    def exchange_time_s(self) -> float:
        """Time spent in serial exchanges during the last sample, s."""
        ...

    @property
    def overrun_s(self) -> float:
        """How late the last sample's work ended against its deadline, s (0: on time)."""
        ...


class SimulatedSide:
    """A :class:`~nmpc_khepera.interfaces.Plant` in simulated time: the sample is applied at :meth:`complete`."""

    def __init__(self, plant: Plant, dt: float) -> None:
        self.plant, self.dt = plant, dt
        self.exchange_time_s = self.overrun_s = 0.0
        self._command = Command.stop()
        self._state = np.zeros(3)

    def reset(self, x0) -> None:
        """Place the plant's robot at ``x0``."""
        self._state = self.plant.reset(x0)

    def start_sample(self, k: int) -> float:
        """Simulated time k·dt."""
        return k * self.dt

    def truth(self) -> np.ndarray:
        """The plant's state."""
        return self._state

    def send(self, command: Command, dt: float) -> float:
        """Keep the command for :meth:`complete` (simulated time does not pass in between)."""
        self._command, self.dt = command, dt
        return time.monotonic()

    def complete(self) -> Applied:
        """Apply the command over the sample."""
        outcome = self.plant.apply(self._command, self.dt)
        self._state = outcome.state
        return outcome


def sensing_for(problem: Problem, plant: Plant) -> Sensing:
    """The sensing of a simulated run: the twin's camera when the plant has one, else the truth.

    The twin's camera is its noise model, or with ``twin.camera=rendered`` the synthetic camera's
    frames of the twin read by the thesis detector (what ``run --emulate`` sees, in simulated time).
    """
    if not plant.measures:
        return Sensing(None, problem.model.axle_length, problem.model.motors, problem.wheel_pi.enabled)
    camera = typing.cast(MeasuringPlant, plant)
    if problem.twin.camera is TwinCameraKind.RENDERED:
        return synthetic_sensing(problem, camera.true_pose, clock=camera.clock)[0]
    return Sensing(TwinCamera(camera), problem.model.axle_length, problem.model.motors, problem.wheel_pi.enabled)


@dataclass
class LoopCounts:
    """What went wrong during a run, counted (``run.json``)."""

    deadline_misses: int = 0
    samples_without_estimate: int = 0
    fallbacks: int = 0
    #: When the loop found the run diverged and stopped it, s (None if never).
    diverged_at_s: float | None = None


def closed_loop(problem: Problem, controller: Controller, plant: Plant,
                progress: Progress | None = None, sensing: Sensing | None = None) -> Trajectory:
    """Run ``problem`` in closed loop, in simulated time, for ``problem.steps`` samples of ``problem.dt``.

    Parameters
    ----------
    problem : Problem
    controller : Controller
        Reset here with ``problem``.
    plant : Plant
        With a camera (``plant.measures``), the controller sees the EKF's estimate.
    progress : callable, optional
        ``progress(k, N)`` after each sample, for progress bars.
    sensing : Sensing, optional
        The sensing chain; by default :func:`sensing_for` the plant.

    Returns
    -------
    Trajectory
        N + 1 rows; the last row's command is the final stop.
    """
    if controller.continuous:
        if plant.measures:
            raise ProblemError("controller.time_base: a continuous-time controller needs the ideal plant; "
                               "valid with --plant khepera: controller.time_base=sampled")
        return _continuous_loop(problem, controller, plant, progress)
    side = SimulatedSide(plant, problem.dt)
    return drive(problem, controller, side, sensing or sensing_for(problem, plant), progress)[0]


def drive(problem: Problem, controller: Controller, side: PlantSide, sensing: Sensing,
          progress: Progress | None = None) -> tuple[Trajectory, LoopCounts]:
    """The loop of :mod:`nmpc_khepera.loop` on any plant side; the record and what went wrong.

    A fault (a :class:`~nmpc_khepera.hardware.link.LinkError`, an interrupt) propagates;
    a caller that keeps the samples recorded before it uses :func:`drive_into`.
    """
    recorder = Recorder(problem)
    counts = LoopCounts()
    drive_into(problem, controller, side, sensing, recorder, counts, progress)
    return recorder.trajectory(problem), counts


def drive_into(problem: Problem, controller: Controller, side: PlantSide, sensing: Sensing,
               recorder: Recorder, counts: LoopCounts, progress: Progress | None = None) -> None:
    """:func:`drive`, recording into ``recorder`` as it goes (kept by the caller on a fault)."""
    steps, dt = problem.steps, problem.dt
    reference = problem.reference
    watch = DivergenceWatch(problem)
    reference_poses = reference.pose(dt * np.arange(steps)) if steps else np.zeros((0, 3))  # once, not per sample
    controller.reset(problem)
    sensing.reset()
    side.reset(problem.x0)
    with interrupt_checkpoints() as checkpoint:
        for k in range(steps):
            checkpoint()  # a signal that CasADi swallowed inside the last step still ends the run
            t = k * dt
            now = side.start_sample(k)
            truth = side.truth()
            sensed = sensing.sense(now, truth)
            feedback_s = prepare_s = 0.0
            known = truth if truth is not None else (sensed.estimate.pose if sensed.estimate is not None else None)
            if watch.check(t, known, reference_poses[k]):
                if counts.diverged_at_s is None:
                    counts.diverged_at_s = watch.diverged_at_s
                    log.warning("t=%.3f s: the run diverged (%s); stopping the robot for the rest of the run",
                                t, watch.reason)
                command = Command.stop(Status.DIVERGED)
            elif not sensed.usable:
                if k:
                    log.warning("t=%.3f s: no recent camera measurement; stopping the robot", t)
                counts.samples_without_estimate += 1
                command = Command.stop()
            else:
                assert sensed.estimate is not None, "usable"
                started = time.perf_counter()
                command = controller.feedback(t, sensed.estimate.pose, reference)
                feedback_s = time.perf_counter() - started
                if not command.is_finite:
                    log.warning("t=%.3f s: %s returned a non-finite command (%s, %s); stopping the robot",
                                t, controller.name, command.v, command.omega)
                    counts.fallbacks += 1
                    command = Command.stop(Status.FALLBACK, feedback_s)
            written = side.send(command, dt)
            if not watch.diverged:
                started = time.perf_counter()
                controller.prepare(t + dt)  # while the robot moves: the next sample's work without x̂
                prepare_s = time.perf_counter() - started
            applied = side.complete()
            sensing.sent(applied.wheels, dt)
            if side.overrun_s > 0:
                counts.deadline_misses += 1
                log.warning("t=%.3f s: deadline missed by %.1f ms", t, side.overrun_s * 1e3)
            recorder.add(k, truth, sensed, command, applied.wheels, {
                "frame_age_s": sensed.frame_age_s, "detect_time_s": sensed.detect_time_s,
                "estimate_time_s": sensed.estimate_time_s, "feedback_time_s": feedback_s,
                "prepare_time_s": prepare_s, "exchange_time_s": side.exchange_time_s,
                "latency_s": written - sensed.taken_at})
            if progress is not None:
                progress(k + 1, steps)
    recorder.finish(side.truth(), Status.DIVERGED if watch.diverged else Status.STOPPED)


class Recorder:
    """The rows of a run as they come; :meth:`trajectory` the record (rows so far when a run ends early)."""

    def __init__(self, problem: Problem) -> None:
        n = problem.steps + 1
        self.dt = problem.dt
        self.rows = 0
        self.states = np.full((n, 3), np.nan)
        self.commands = np.zeros((n, 2))
        self.applied = np.zeros((n, 2))
        self.solve_times = np.zeros(n)
        self.iterations = np.zeros(n, dtype=int)
        self.slack = np.zeros(n)
        self.statuses = np.full(n, Status.STOPPED.value, dtype=object)
        self.measured = np.full((n, 3), np.nan)
        self.estimated = np.full((n, 3), np.nan)
        self.timing = {name: np.full(n, np.nan) for name in TIMING_COLUMNS}

    def add(self, k: int, truth, sensed, command: Command, wheels: np.ndarray, timing: dict[str, float]) -> None:
        """Sample k: the pose it started from, what was sensed, the command, the wheel speeds sent, its timing."""
        estimate = sensed.estimate.pose if sensed.estimate is not None else np.full(3, np.nan)
        self.states[k] = truth if truth is not None else estimate
        self.measured[k] = sensed.measured
        self.estimated[k] = estimate
        self.commands[k] = command.v, command.omega
        self.applied[k] = wheels
        self.solve_times[k] = command.info.solve_time_s or timing["feedback_time_s"]
        self.iterations[k] = command.info.iterations
        self.slack[k] = command.info.slack_m
        diverged = command.info.status is Status.DIVERGED
        self.statuses[k] = command.info.status.value if sensed.usable or diverged else Status.STOPPED.value
        for name, value in timing.items():
            self.timing[name][k] = value
        self.rows = k + 1

    def finish(self, truth, status: Status = Status.STOPPED) -> None:
        """The last row: the pose the run ended in, the robot stopped (``status``: ``diverged`` after a divergence)."""
        self.statuses[self.rows] = status.value
        if truth is not None:
            self.states[self.rows] = truth
        else:  # a real robot: the last estimate stands for it
            self.states[self.rows] = self.estimated[self.rows - 1] if self.rows else np.nan
        self.rows += 1

    def trajectory(self, problem: Problem) -> Trajectory:
        """The record of the rows so far (a run ended early has fewer than N + 1)."""
        n = self.rows
        times = self.dt * np.arange(n)
        return _trajectory(problem, times, self.states[:n], self.commands[:n], self.applied[:n],
                           self.solve_times[:n], self.iterations[:n], self.statuses[:n],
                           self.measured[:n], self.estimated[:n],
                           {name: values[:n] for name, values in self.timing.items()},
                           self.slack[:n] if problem.obstacles or problem.arena is not None else None)


def _trajectory(problem, times, states, commands, applied, solve_times, iterations, statuses, measured=None,
                estimated=None, timing=None, slack=None) -> Trajectory:
    """The record of a run; ``commands`` are (v, ω) as commanded, ``applied`` the plant's wheel speeds."""
    reference = problem.reference
    sample = reference.sample(times)
    wheels = UnicycleModel(problem.model.axle_length).wheel_speeds(commands[:, 0], commands[:, 1])
    return Trajectory(
        t=times, x=states[:, 0], y=states[:, 1], theta=states[:, 2],
        x_ref=sample.x, y_ref=sample.y, theta_ref=sample.theta,
        v=commands[:, 0], omega=commands[:, 1], v_left=wheels[:, 0], v_right=wheels[:, 1],
        solve_time_s=solve_times, status=statuses, iterations=iterations,
        v_ref=sample.v, omega_ref=sample.omega, v_left_applied=applied[:, 0], v_right_applied=applied[:, 1],
        measured=measured, estimated=estimated, timing=timing, slack=slack,
    )  # fmt: skip


#: Tolerances of the adaptive integration in continuous time (Dormand–Prince, like ode45).
CONTINUOUS_RTOL = 1e-8
CONTINUOUS_ATOL = 1e-11
#: A continuous run whose state leaves this box (m, m/s, rad) has diverged: integration stops there.
DIVERGED_BEYOND = 1e3


def _continuous_loop(problem: Problem, controller, plant, progress: Progress | None) -> Trajectory:
    """Plant and controller dynamics integrated together; the rows sample the solution at k·dt.

    The controller provides ``internal`` (its state after ``reset``) and
    ``continuous_dynamics(t, x, z, reference) -> (v, ω, ż)``; the plant provides
    ``derivative(x, v, ω)`` and ``actuate(v, ω)``, the (v, ω) its wheels are
    given (the applied columns sample it at k·dt).
    """
    steps, dt = problem.steps, problem.dt
    reference = problem.reference
    times = dt * np.arange(steps + 1)
    controller.reset(problem)
    x0 = plant.reset(problem.x0)
    z0 = np.asarray(controller.internal, dtype=float)
    n = len(x0)

    def rhs(t, s):
        v, omega, dz = controller.continuous_dynamics(t, s[:n], s[n:], reference)
        return np.concatenate([plant.derivative(s[:n], v, omega), dz])

    def diverged(t, s):
        return DIVERGED_BEYOND - np.max(np.abs(s))

    diverged.terminal = True  # type: ignore[attr-defined]  # solve_ivp reads this attribute of an event
    started = time.perf_counter()
    solution = solve_ivp(rhs, (0.0, times[-1]), np.concatenate([x0, z0]), method="RK45", t_eval=times,
                         rtol=CONTINUOUS_RTOL, atol=CONTINUOUS_ATOL, events=diverged)
    if not solution.success or solution.status == 1:
        log.warning("t=%.3f s: continuous integration stopped (%s); the robot is stopped from here",
                    solution.t[-1] if solution.t.size else 0.0,
                    "state diverged" if solution.status == 1 else solution.message)
    elapsed = time.perf_counter() - started
    reached = solution.y.shape[1]
    states = np.full((steps + 1, n), np.nan)
    states[:reached] = solution.y[:n].T
    commands = np.zeros((steps + 1, 2))
    actuated = np.zeros((steps + 1, 2))
    statuses = np.full(steps + 1, Status.OK.value, dtype=object)
    for k in range(min(reached, steps)):
        v, omega, _ = controller.continuous_dynamics(times[k], solution.y[:n, k], solution.y[n:, k], reference)
        commands[k] = v, omega
        actuated[k] = plant.actuate(v, omega)
        if progress is not None:
            progress(k + 1, steps)
    if reached < steps + 1:  # the integrator stopped early: hold the last state, robot stopped
        states[reached:] = states[reached - 1]
        statuses[reached - 1 :] = Status.FALLBACK.value
        commands[reached - 1 :] = 0.0
        actuated[reached - 1 :] = 0.0
    statuses[steps] = Status.STOPPED.value
    plant.reset(states[-1])
    controller.internal = solution.y[n:, -1].copy()
    solve_times = np.full(steps + 1, elapsed / max(steps, 1))  # the integration is shared by all samples
    applied = UnicycleModel(problem.model.axle_length).wheel_speeds(actuated[:, 0], actuated[:, 1])
    return _trajectory(problem, times, states, commands, applied, solve_times, np.zeros(steps + 1, dtype=int),
                       statuses)


def run(problem: Problem, controller_name: str, seed: int | None = None, progress: Progress | None = None):
    """Build the named controller and the problem's plant, and run :func:`closed_loop`.

    Returns
    -------
    (Trajectory, Controller)
    """
    controller = make_controller(controller_name, problem.controller)
    return closed_loop(problem, controller, make_plant(problem, seed), progress), controller
