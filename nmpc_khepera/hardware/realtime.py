"""The robot's side of the loop: a serial link in wall-clock time (:class:`RobotSide`), and :func:`run_realtime`.

The loop itself is :func:`nmpc_khepera.loop.drive`, the same engine as the
simulation's; here is what makes it real time:

* :class:`RobotSide` starts each sample on its tick (k·Ts from the start),
  sends the command's first wheel speeds as soon as the feedback has it, and
  finishes the sample through :class:`~nmpc_khepera.hardware.actuation.Actuation`
  (rounding, dithering or the wheel PI, as on the twin) up to the next tick;
* a watchdog thread armed with a deadline stops the robot when no command
  followed the last one within 2 Ts (a stalled controller or a hung camera),
  so that its ``D,0,0`` is on the wire in time;
* two replies later than Ts in a row mean a degraded link: the run ends.

Every way out stops the robot: the end of the run, an exception, Ctrl-C, the
watchdog. Link faults end the run but not the record: :func:`run_realtime`
returns what it recorded, with the fault and whether the final stop was
confirmed (:class:`RunRecord`). With an emulated robot the record holds the
true pose (``pose_source`` truth), on a real one the estimate.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..command import Command
from ..interfaces import Controller
from ..loop import LoopCounts, Recorder, drive_into
from ..plant import Applied
from ..problem import Problem
from ..sensing import Sensing
from ..trajectory import Trajectory
from .actuation import Actuation
from .link import LinkDegraded, LinkError
from .protocol import Letter, encode_command, wire_time_s

log = logging.getLogger(__name__)

_STOP = encode_command(Letter.SET_SPEED, 0, 0)


class Watchdog(threading.Thread):
    """Stops the robot when no command followed the last one within ``limit`` seconds.

    Each command arms a deadline, ``limit − lead`` after it was sent; the
    thread sleeps until then (or the next command), so the stop does not wait
    for a polling tick. ``lead`` is what the stop needs to reach the robot:
    its time on the wire and a wake-up allowance. One stop per stall: the
    watchdog re-arms with the next command.

    Parameters
    ----------
    link : SerialLink
        What :meth:`SerialLink.stop` is called on.
    limit : float
        Longest time without a command, s (2 Ts).
    lead : float
        How much earlier than ``limit`` the stop is sent, s.
    clock : callable
        The clock of the send times given to :meth:`fed` (``time.monotonic``).
    """

    def __init__(self, link, limit: float, lead: float = 0.0, clock=time.monotonic) -> None:
        super().__init__(name="watchdog", daemon=True)
        self.link, self.limit, self.lead, self.clock = link, limit, lead, clock
        self.trips = 0
        self.deadline: float | None = None  # not armed before the first command
        self._wake = threading.Condition()
        self._done = False

    def fed(self, sent_at: float) -> None:
        """A command was sent at ``sent_at`` (on :attr:`clock`): the stop is due ``limit − lead`` later."""
        with self._wake:
            self.deadline = sent_at + self.limit - self.lead
            self._wake.notify()

    def run(self) -> None:
        """Wait for each deadline and stop the robot when one passes without a command."""
        while self._due():
            self.trips += 1
            log.error("watchdog: no command for %.3f s; stopping the robot", self.limit)
            self.link.stop()

    def _due(self) -> bool:
        """Wait for the deadline: True when it passed (and disarm), False when finished."""
        with self._wake:
            while not self._done:
                if self.deadline is None:
                    self._wake.wait()
                    continue
                remaining = self.deadline - self.clock()
                if remaining <= 0:
                    self.deadline = None
                    return True
                self._wake.wait(remaining)
            return False

    def finish(self) -> None:
        """Disarm and end the thread (it completes a stop under way); see :meth:`join`."""
        with self._wake:
            self._done = True
            self._wake.notify()


class ReplyMonitor:
    """The loop's check that the robot answers within Ts: twice late in a row is :class:`LinkDegraded`.

    One late reply is a hiccup (a busy host); two in a row mean every command lands a sample late.

    Parameters
    ----------
    link : SerialLink
        Whose :attr:`~SerialLink.reply_time_s` is checked after each exchange.
    ts : float
        The sample time, s.
    """

    LATE_IN_A_ROW = 2

    def __init__(self, link, ts: float) -> None:
        self.link, self.ts = link, ts
        self.late = 0

    def checked(self, call, *args):
        """``call(*args)``, an exchange on the link, then :meth:`observe` its reply time."""
        result = call(*args)
        self.observe(self.link.reply_time_s)
        return result

    def observe(self, reply_time_s: float) -> None:
        """One exchange took ``reply_time_s``; raises :class:`LinkDegraded` at the second late one in a row."""
        self.late = self.late + 1 if reply_time_s > self.ts else 0
        if self.late >= self.LATE_IN_A_ROW:
            raise LinkDegraded(f"link degraded: replies take {reply_time_s:.2f} s > Ts = {self.ts:.2f} s")


class LinkWheels:
    """The robot's wheels over the serial link, on the wall clock (:class:`~nmpc_khepera.hardware.actuation.Wheels`).

    Each command feeds the watchdog. A wheel command is written without waiting for its ``d``
    (:meth:`SerialLink.request`); the reply is collected before the next exchange or before the
    sample's wait (:meth:`hold_until`), so the controller's ``prepare`` runs while it travels, and
    every reply time is checked (:class:`ReplyMonitor`). ``written_at`` is when the last command's
    last byte was on the wire (:attr:`SerialLink.on_wire_at`).
    """

    def __init__(self, link, watchdog: "Watchdog", monitor: ReplyMonitor) -> None:
        self.link, self.watchdog, self.monitor = link, watchdog, monitor
        self.exchange_s = 0.0
        self.written_at = 0.0

    def now(self) -> float:
        """``time.monotonic()``."""
        return time.monotonic()

    def send(self, left: int, right: int) -> None:
        """``D,left,right``, its reply collected later."""
        self.collect()
        started = time.monotonic()
        self.watchdog.fed(started)  # the deadline counts from the write (just before it), not from the reply
        self.link.request(Letter.SET_SPEED, left, right)
        self.exchange_s += time.monotonic() - started
        self.written_at = self.link.on_wire_at

    def collect(self) -> None:
        """Wait for the outstanding reply, if any, and check its time."""
        started = time.monotonic()
        if self.link.collect() is not None:
            self.monitor.observe(self.link.reply_time_s)
        self.exchange_s += time.monotonic() - started

    def read_encoders(self) -> tuple[int, int]:
        """``H``."""
        self.collect()
        started = time.monotonic()
        counts = self.monitor.checked(self.link.read_position)
        self.exchange_s += time.monotonic() - started
        return counts

    def hold_until(self, t: float) -> float:
        """Collect the outstanding reply, then sleep until ``t``; when the reply was in."""
        self.collect()
        ready = time.monotonic()
        if t > ready:
            time.sleep(t - ready)
        return ready


class RobotSide:
    """A robot (emulated or real) over a serial link in wall-clock time: a :class:`~nmpc_khepera.loop.PlantSide`.

    Parameters
    ----------
    wheels : LinkWheels
    actuation : Actuation
    ts : float
        The sample time, s: sample k starts at k·Ts after :meth:`reset`.
    truth : callable, optional
        The true pose now (an emulated robot); None on a real robot.
    """

    def __init__(self, wheels: LinkWheels, actuation: Actuation, ts: float,
                 truth: Callable[[], np.ndarray] | None = None) -> None:
        self.wheels, self.actuation, self.ts, self._truth = wheels, actuation, ts, truth
        self.started = self.tick = 0.0

    @property
    def exchange_time_s(self) -> float:
        """Serial exchanges in the last sample, s."""
        return self.wheels.exchange_s

    @property
    def overrun_s(self) -> float:
        """How late the last sample's work (its last reply included) ended against the next tick, s."""
        return self.actuation.overrun_s

    def reset(self, x0) -> None:
        """The robot stands where it is (``x0`` is the problem's belief); the clock starts now."""
        self.actuation.reset(self.wheels)
        self.started = time.monotonic()

    def start_sample(self, k: int) -> float:
        """Wait for tick k; the present, ``time.monotonic``."""
        self.tick = self.started + k * self.ts
        self.wheels.hold_until(self.tick)
        self.wheels.exchange_s = 0.0
        return time.monotonic()

    def truth(self) -> np.ndarray | None:
        """The emulated robot's true pose; None on a real robot."""
        return None if self._truth is None else self._truth()

    def send(self, command: Command, dt: float) -> float:
        """The sample's first wheel command on the wire; when its last byte was."""
        self.actuation.begin(command, self.tick + dt, self.wheels)
        return self.wheels.written_at

    def complete(self) -> Applied:
        """The rest of the sample's commands, up to the next tick."""
        sent = self.actuation.complete(self.wheels)
        truth = self.truth()
        return Applied(np.full(3, np.nan) if truth is None else truth, Actuation.mean_wheel_speeds(sent))


@dataclass
class RunRecord:
    """What a real-time run recorded, and how it ended.

    ``link_error`` says why the run ended early (None: it ran to the end);
    ``robot_stopped`` is True when the final D,0,0 was confirmed by a fresh exchange.
    """

    trajectory: Trajectory
    counts: LoopCounts
    watchdog_trips: int = 0
    garbled_replies: int = 0
    refused_replies: int = 0
    retries: int = 0
    link_error: str | None = None
    robot_stopped: bool = False
    interrupted: bool = False  # Ctrl-C or SIGTERM ended the run (the robot stopped, the record kept)

    @property
    def samples(self) -> int:
        """Samples run (the rows but the final stop)."""
        return len(self.trajectory) - 1


def run_realtime(problem: Problem, controller: Controller, link, sensing: Sensing,
                 truth: Callable[[], np.ndarray] | None = None, dithering: bool = False,
                 progress: bool = True) -> RunRecord:
    """Run ``problem.steps`` samples of ``problem.dt`` in real time on ``link``; always stops the robot at the end.

    Parameters
    ----------
    problem : Problem
    controller : Controller
    link : SerialLink
    sensing : Sensing
        The camera stream, detector and EKF (the same object the simulation uses).
    truth : callable, optional
        The emulated robot's true pose; the record's pose is the estimate without it.
    dithering : bool
        Dither the wheel commands within each sample (up to 50 slots, none shorter than a 2 ms exchange).
    progress : bool
        A live one-line status on a terminal.

    A link fault (:class:`~nmpc_khepera.hardware.link.LinkError`, degraded or broken) ends the loop early;
    it is logged and kept in :attr:`RunRecord.link_error`, with the samples recorded so far. An
    interrupt (Ctrl-C, SIGTERM) also returns the record so far, with :attr:`RunRecord.interrupted`:
    the caller decides what to keep and ends with 130.
    """
    ts = problem.dt
    recorder, counts = Recorder(problem), LoopCounts()
    monitor = ReplyMonitor(link, ts)
    # The stop must be on the robot within 2 Ts: send it early by its wire time and a tenth of Ts to wake and write.
    watchdog = Watchdog(link, 2 * ts, wire_time_s(_STOP, link.baudrate) + ts / 10)
    actuation = Actuation(problem.model.axle_length, problem.wheel_pi, max(ts / 50, 0.002) if dithering else None)
    side = RobotSide(LinkWheels(link, watchdog, monitor), actuation, ts, truth)
    status = _StatusLine(recorder, counts) if progress and sys.stderr.isatty() else None
    link_error, interrupted = None, False
    watchdog.start()
    try:
        drive_into(problem, controller, side, sensing, recorder, counts, status)
    except LinkError as exc:  # a runtime fault: the record so far is the user's, keep it
        link_error = str(exc)
        log.error("%s; the loop stopped after %d samples", exc, recorder.rows)
        recorder.finish(_truth_or_none(side))
    except KeyboardInterrupt:  # the user's stop: the robot is stopped below, the record so far kept
        interrupted = True
        recorder.finish(_truth_or_none(side))
    finally:
        watchdog.finish()  # the final stop is the last word
        stopped = link.stop()
        watchdog.join(timeout=1.0)
        if status is not None:
            sys.stderr.write("\n")
    return RunRecord(recorder.trajectory(problem), counts, watchdog.trips, link.garbled, link.refused, link.retried,
                     link_error, stopped, interrupted)


def _truth_or_none(side: RobotSide) -> np.ndarray | None:
    """The true pose for the record's last row, if the emulator still answers (a fault may have taken it)."""
    try:
        return side.truth()
    except LinkError:
        return None


class _StatusLine:
    """The live one-line status of a run on a terminal."""

    def __init__(self, recorder: Recorder, counts: LoopCounts) -> None:
        self.recorder, self.counts = recorder, counts

    def __call__(self, k: int, steps: int) -> None:
        r = self.recorder
        i = r.rows - 1
        latency = r.timing["latency_s"][i]
        sys.stderr.write(f"\r{k}/{steps}  t={i * r.dt:6.2f} s  v={r.commands[i, 0]:+.3f} m/s  "
                         f"ω={r.commands[i, 1]:+.2f} rad/s  latency={latency * 1e3:5.2f} ms  "
                         f"misses={self.counts.deadline_misses}")


def _percentiles(values: np.ndarray) -> tuple[float | None, float | None]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None, None
    return float(np.percentile(finite, 50)), float(np.percentile(finite, 99))


def run_summary(record: RunRecord, sensing: Sensing) -> dict:
    """The ``run.json`` object: latency and frame age (p50, p99), and every fault counted (docs/design.md §6)."""
    timing = record.trajectory.timing or {}
    samples = slice(0, record.samples)  # the final row is the stop, not a sample
    latency = _percentiles(timing["latency_s"][samples]) if timing else (None, None)
    age = _percentiles(timing["frame_age_s"][samples]) if timing else (None, None)
    measurements = sensing.measurements
    return {
        "samples": record.samples,
        "latency_p50_s": latency[0],
        "latency_p99_s": latency[1],
        "frame_age_p50_s": age[0],
        "frame_age_p99_s": age[1],
        "deadline_misses": record.counts.deadline_misses,
        "watchdog_trips": record.watchdog_trips,
        "retries": record.retries,
        "garbled_replies": record.garbled_replies,
        "refused_replies": record.refused_replies,
        "frames_dropped": measurements.dropped if measurements is not None else 0,
        "samples_out_of_view": sensing.out_of_view,
        "samples_without_estimate": record.counts.samples_without_estimate,
        "fallbacks": record.counts.fallbacks,
        "diverged_at_s": record.counts.diverged_at_s,
        "link_error": record.link_error,
        "robot_stopped": record.robot_stopped,
        "interrupted": record.interrupted,
    }
