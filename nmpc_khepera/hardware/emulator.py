"""A Khepera on a pseudo-terminal: answers the K-Team protocol in real time from the digital twin.

``KheperaEmulator`` opens a pty, serves it from a thread and exposes the
device path (``.port``). The twin's physics advance with a clock (the wall
clock unless one is injected) under the last ``D`` command, or under the
robot's own position control after a ``C``. Faults can be injected: dropped
replies, garbled bytes, extra delay, and a disconnect after some time.

The physics catch up when a command arrives, over the gap since the last one,
in at most :data:`MAX_GAP_STEPS` of the twin's exact steps (the wheels' lag,
friction and stiction are exact over any step; the pose follows the arc of
the wheels' mean speeds, exact once they have settled). So a reply costs the
same however long the robot sat idle. Only a ``C`` motion is stepped at the
position control's period, for as long as the wheels move.

Commands the robot refuses (unknown, wrong fields, a speed beyond ±127, an
LED that does not exist) get the error line :data:`ERROR_REPLY`, as the
K-Team firmware answers. ``O`` reads a constant ambient level with seeded
noise. The walls of the twin's arena (``twin.arena``, none by default) and its
obstacles (``twin.obstacles``) are a physical contact
(:meth:`~nmpc_khepera.plant.khepera.KheperaTwin.held`, after every physics
step) and ``N`` reads them through the IR model of
:func:`nmpc_khepera.world.proximity`; with none in range it reads "nothing near".

Wire time (``baudrate``; None models none). A pty delivers bytes at once, so
the emulator models the serial line at the configured rate, 8N2, 11 bits per
character (:func:`~nmpc_khepera.hardware.protocol.wire_time_s`): a command
line counts as arrived :func:`wire_time_s` of the line after its first byte
was read (or after the previous line's last byte, whichever is later), and
only then is it answered; its reply is written only once its last byte would
have reached the host, ``wire_time_s(reply)`` after the robot answered, so
the host receives the complete line when the real one would. The physics
are read when the robot answers (before the reply's wire time), a ``D``
takes effect when its line has arrived.

Like the robot, the emulator answers one command at a time, in order: with an
extra delay, a command that arrives while another is being answered waits in
the input buffer. Every command is logged with its arrival time (its last byte, as
modelled) and the time its answer went out (:attr:`KheperaEmulator.received`),
so tests can prove from the robot's side when a stop arrived and whether
commands queued up. :mod:`nmpc_khepera.hardware.emulator_process` runs one in
its own process.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..bounds import bounded, check_ranges
from ..errors import ProblemError
from ..fastcall import FastFunction
from ..model import ENCODER_PULSE_M, SPEED_UNIT_M_S, DynamicModel
from ..plant.khepera import KheperaTwin
from .protocol import MAX_SPEED_UNITS, Letter, ProtocolError, decode_command, encode_refusal, encode_reply, wire_time_s

log = logging.getLogger(__name__)

#: Reply to a command the robot refuses (the K-Team firmware answers with an error line).
ERROR_REPLY = encode_refusal("Protocol error")
#: Physics steps per catch-up over a gap, however long (with 2 ms substeps: exact up to 20 ms).
MAX_GAP_STEPS = 10
#: The position control (``C``): its period, s, gain, units per pulse of error, and top speed, units.
POSITION_PERIOD_S, POSITION_GAIN, POSITION_SPEED_UNITS = 0.01, 0.2, 20
#: Below this, units, a wheel counts as at rest (``E`` then reads 0).
AT_REST_UNITS = 0.05
#: What ``O`` reads: mean and noise σ. The Khepera's ambient reading is high (~500) in the dark.
AMBIENT_LEVEL, AMBIENT_SIGMA = 450.0, 3.0
#: The Khepera II's serial rates, baud (its mode switch); the ones ``SerialLink`` accepts.
BAUDRATES = (9600, 19200, 38400, 57600, 115200)


@dataclass(frozen=True)
class Faults:
    """Faults to inject: probabilities per reply, seconds for delays and the disconnect.

    Every value is checked on construction, so the serving thread never meets
    a value it cannot use; ``emulate`` reads its options with the same ranges.
    """

    drop_rate: float = bounded(0.0, 0.0, 1.0, high_open=True)
    garble_rate: float = bounded(0.0, 0.0, 1.0, high_open=True)
    extra_delay_s: float = bounded(0.0, 0.0, 10.0, "s")
    disconnect_after_s: float | None = bounded(None, 0.0, 604800.0, "s")  # up to a week

    def __post_init__(self) -> None:
        check_ranges(self, "Faults.")


@dataclass
class Received:
    """One command line as the emulated robot got it.

    Attributes
    ----------
    at : float
        When its last byte arrived (``time.monotonic``).
    line : bytes
        The command line.
    answered_at : float or None
        When the robot finished it and its reply (if any) went out; None while it waits.
    reply : bytes or None
        The reply written; None when dropped (or not answered yet).
    """

    at: float
    line: bytes
    answered_at: float | None = None
    reply: bytes | None = None


class KheperaEmulator:
    """Serve the protocol on a pty from a :class:`KheperaTwin`.

    Use as a context manager, or call :meth:`start` and :meth:`close`.

    Parameters
    ----------
    twin : KheperaTwin, optional
        The physics; a default twin otherwise.
    faults : Faults, optional
        Faults to inject; none by default.
    seed : int
        Seed of the fault draws.
    version : (float, float)
        What ``B`` answers, (BIOS, protocol).
    log_size : int
        How many of the latest commands :attr:`received` keeps.
    clock : callable, optional
        The physics' time source, s (``time.monotonic`` by default; a test injects one to make idle gaps).
        The receive log, the wire time and the fault timing keep the wall clock.
    baudrate : int, optional
        Model the wire time at this rate, one of :data:`BAUDRATES`; None (default) models none.

    Attributes
    ----------
    physics_steps : int
        The twin's steps taken so far: the work replies cost.
    """

    def __init__(self, twin: KheperaTwin | None = None, faults: Faults | None = None, seed: int = 0,
                 version: tuple[float, float] = (5.02, 5.01), log_size: int = 10000,
                 clock: Callable[[], float] = time.monotonic, baudrate: int | None = None) -> None:
        if baudrate is not None and baudrate not in BAUDRATES:
            raise ProblemError(f"baudrate: must be one of {', '.join(map(str, BAUDRATES))} or None, got {baudrate!r}")
        self.twin = twin or KheperaTwin()
        self.faults = faults or Faults()
        self.baudrate = baudrate
        self.version = version
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._sensor_rng = np.random.default_rng([seed, 1])  # its own: sensor reads leave the fault draws alone
        self._step = FastFunction(DynamicModel(self.twin.settings.motors, self.twin.model.axle_length).truth_step)
        self._targets: tuple[int, int] | None = None  # encoder targets of a C; None in speed mode
        self.physics_steps = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._lock = threading.Lock()  # the twin is shared with the loop reading the true pose
        self._running = False
        self._thread: threading.Thread | None = None
        self._last = clock()
        self._started = time.monotonic()
        self.replies = 0
        self.leds: dict[int, int] = {}
        self._received: collections.deque[Received] = collections.deque(maxlen=log_size)

    def __enter__(self) -> "KheperaEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> "KheperaEmulator":
        """Start serving in a background thread."""
        self._running = True
        self._started, self._last = time.monotonic(), self._clock()
        self._thread = threading.Thread(target=self._serve, name="khepera-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and close the pty."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError as exc:  # already closed by an injected disconnect
                    log.debug("emulator: closing fd %d: %s", fd, exc)

    def true_pose(self) -> np.ndarray:
        """The emulated robot's pose now (the physics advanced to the present)."""
        with self._lock:
            self._advance()
            return self.twin.state.copy()

    @property
    def received(self) -> list[Received]:
        """The latest commands, oldest first, with their arrival and answer times."""
        with self._lock:
            return list(self._received)

    @property
    def touching(self) -> bool:
        """Whether the body was at a wall or an obstacle after the last physics step (``twin.touching``)."""
        return self.twin.touching

    @property
    def commanded(self) -> tuple[int, int]:
        """The last wheel command received."""
        return self.twin.commanded

    def _advance(self) -> None:
        """Bring the physics to the clock's present (call with the lock held)."""
        now = self._clock()
        gap, self._last = now - self._last, max(now, self._last)
        while gap > 0 and self._targets is not None:  # a C motion: closed loop, one control period at a time
            period, previous, encoders = min(POSITION_PERIOD_S, gap), self.twin.commanded, self.twin.encoders.copy()
            self.twin.commanded = self._position_command()
            self._hold(period)
            gap -= period
            # Arrived (a zero command held, the wheels at rest) or stuck below break-away (a command held, the
            # wheels not turning at all; a wheel merely reversing through rest still turns): nothing will change.
            stuck = np.array_equal(encoders, self.twin.encoders)
            if self.twin.commanded == previous and self._at_rest().all() and (previous == (0, 0) or stuck):
                break
        if gap > 0:
            self._hold(gap)

    def _hold(self, duration: float) -> None:
        """Hold the commanded wheel speeds for ``duration`` s in at most :data:`MAX_GAP_STEPS` exact steps.

        The walls and obstacles act after every step (``twin.held``): the body stays inside the walls and
        outside the obstacles, its wheels keep their speeds and slip, the encoders keep counting.
        """
        twin = self.twin
        steps = min(max(math.ceil(duration / twin.settings.substep_s - 1e-9), 1), MAX_GAP_STEPS)
        h, units = duration / steps, np.array(twin.commanded, dtype=float)
        z = np.concatenate([twin.state, twin.wheels])
        for _ in range(steps):
            z, travel = self._step(z, units, h)
            z = twin.held(z)
            twin.encoders += travel / ENCODER_PULSE_M
        twin.state, twin.wheels = z[:3].copy(), z[3:].copy()
        twin.time += duration
        self.physics_steps += steps

    def _position_command(self) -> tuple[int, int]:
        """The position control's wheel commands: proportional to the error, bounded, 0 within ~2 pulses."""
        assert self._targets is not None, "only in position mode"
        errors = np.array(self._targets) - self.twin.encoders
        left, right = np.clip(np.round(POSITION_GAIN * errors), -POSITION_SPEED_UNITS, POSITION_SPEED_UNITS)
        return int(left), int(right)

    def _at_rest(self) -> np.ndarray:
        return np.abs(self.twin.wheels) / SPEED_UNIT_M_S < AT_REST_UNITS

    def _motor_status(self) -> list[int]:
        """``K``'s fields: per wheel on target (1) or moving (0), mode (0 position, 1 speed), error, pulses."""
        at_rest = self._at_rest()
        fields = []
        for i in range(2):
            on_target = int(self.twin.commanded[i] == 0 and at_rest[i])
            if self._targets is None:
                fields += [on_target, 1, 0]
            else:
                fields += [on_target, 0, int(round(self._targets[i] - self.twin.encoders[i]))]
        return fields

    def _ambient(self, level: float, sigma: float) -> list[int]:
        """Eight ambient readings around ``level`` with seeded noise, in 0 … 1023."""
        values = np.clip(np.round(self._sensor_rng.normal(level, sigma, 8)), 0, 1023)
        return [int(v) for v in values]

    def _reply(self, line: bytes) -> bytes:
        try:
            letter, values = decode_command(line)
        except ProtocolError:
            return ERROR_REPLY
        with self._lock:
            self._advance()
            twin = self.twin
            if letter is Letter.SET_SPEED:
                twin.commanded, self._targets = (values[0], values[1]), None
                return encode_reply(letter)
            if letter is Letter.READ_SPEED:  # measured, as the robot's own speed estimate
                speeds = np.clip(np.round(twin.wheels / SPEED_UNIT_M_S), -MAX_SPEED_UNITS, MAX_SPEED_UNITS)
                return encode_reply(letter, *(int(v) for v in speeds))
            if letter is Letter.SET_POSITION:
                twin.encoders[:] = values
                return encode_reply(letter)
            if letter is Letter.READ_POSITION:
                return encode_reply(letter, *twin.read_encoders())
            if letter is Letter.VERSION:
                return encode_reply(letter, *self.version)
            if letter is Letter.LED:
                led, state = values
                self.leds[led] = 1 - self.leds.get(led, 0) if state == 2 else state
                return encode_reply(letter)
            if letter is Letter.SET_TARGET:
                self._targets = (values[0], values[1])
                return encode_reply(letter)
            if letter is Letter.MOTOR_STATUS:
                return encode_reply(letter, *self._motor_status())
            if letter is Letter.AMBIENT:
                return encode_reply(letter, *self._ambient(AMBIENT_LEVEL, AMBIENT_SIGMA))
            return encode_reply(letter, *twin.proximity(self._sensor_rng))  # walls and obstacles, or nothing near

    def _wire_s(self, line: bytes) -> float:
        """How long ``line`` takes on the modelled wire, s (0 without a baud rate)."""
        return wire_time_s(line, self.baudrate) if self.baudrate is not None else 0.0

    def _serve(self) -> None:
        buffer = b""
        first_byte_at = 0.0  # when the first byte of the line being read came in
        line_free_at = 0.0  # when the host's previous line finished arriving on the modelled wire
        waiting: collections.deque[Received] = collections.deque()  # arrived, not answered yet
        free_at = 0.0  # when the robot finished its previous command
        sending: tuple[float, Received, bytes] | None = None  # a reply on the wire: its last byte's time, entry, bytes
        while self._running:
            now = time.monotonic()
            if self.faults.disconnect_after_s is not None and now - self._started > self.faults.disconnect_after_s:
                log.info("emulator: disconnecting (injected fault)")
                self._running = False
                os.close(self._master)
                self._master = -1
                return
            if sending is not None and now >= sending[0]:  # the reply's last byte is due at the host: write it
                self._send(sending[1], sending[2])
                sending, free_at = None, time.monotonic()
                continue
            # One command at a time, in order, each taking the extra delay.
            due = max(waiting[0].at, free_at) + self.faults.extra_delay_s if waiting and sending is None else math.inf
            if now >= due:
                entry = waiting.popleft()
                reply = self._respond(entry)
                if reply is None:
                    self._send(entry, None)
                    free_at = time.monotonic()
                else:
                    sending = (time.monotonic() + self._wire_s(reply), entry, reply)
                continue
            wake = min(due, sending[0]) if sending is not None else due
            ready, _, _ = select.select([self._master], [], [], min(wake - now, 0.01))
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 256)
            except OSError:
                return
            arrived = time.monotonic()
            if not buffer:
                first_byte_at = arrived
            buffer += chunk
            while True:
                cut = min((i for i in (buffer.find(b"\r"), buffer.find(b"\n")) if i >= 0), default=-1)
                if cut < 0:
                    break
                line, buffer = buffer[: cut + 1], buffer[cut + 1 :]
                if self.baudrate is None:
                    at = arrived
                else:  # its last byte: a wire time after its first, which follows the previous line's last
                    at = max(max(first_byte_at, line_free_at) + self._wire_s(line), arrived)
                    line_free_at = at
                first_byte_at = arrived  # the next line's first byte came in this chunk (if any)
                if line.strip(b"\r\n"):
                    entry = Received(at, line)
                    with self._lock:
                        self._received.append(entry)
                    waiting.append(entry)

    def _respond(self, entry: Received) -> bytes | None:
        """The robot's reply to ``entry``, with the injected faults: None when dropped."""
        reply: bytes | None = self._reply(entry.line)
        if self._rng.random() < self.faults.drop_rate:
            reply = None
        elif self._rng.random() < self.faults.garble_rate and reply is not None:
            garbled = bytearray(reply)
            garbled[int(self._rng.integers(0, max(len(garbled) - 2, 1)))] ^= 0x55
            reply = bytes(garbled)
        return reply

    def _send(self, entry: Received, reply: bytes | None) -> None:
        """Stamp ``entry`` answered and write its reply (if any)."""
        with self._lock:
            entry.answered_at, entry.reply = time.monotonic(), reply  # stamped before the host can answer it
        if reply is None:
            return
        try:
            os.write(self._master, reply)
            self.replies += 1
        except OSError:
            self._running = False
