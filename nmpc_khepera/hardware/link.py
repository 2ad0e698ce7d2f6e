"""The serial link to a Khepera (pyserial): one locked command/reply exchange at a time.

8 data bits, no parity, 2 stop bits, a configurable baud rate, read and write
timeouts. Each exchange flushes the input first, checks the reply's letter
and fields, and retries a bounded number of times; garbled or missing replies
are counted. An error reply (``z,…``) is the robot refusing the command: it
raises :class:`RobotRefused` at once, since sending it again would be refused again.

A K-Team reply carries only its command's letter, so a late reply to one
``D`` looks just like the reply to the next. The link therefore keeps exactly
one request outstanding: it sends the next only once the reply came, or once
``timeout`` passed without one (the reply is then taken as lost). Keep
``timeout`` above the robot's slowest reply; the default, 0.5 s, is far above
a healthy Khepera's few milliseconds (a few tens at 9600 baud).

``stop()`` sends ``D,0,0`` and confirms it with a fresh ``E``: the robot keeps
its last speed forever, so every way out of a loop must call it.
"""

from __future__ import annotations

import logging
import termios
import threading
import time
from dataclasses import dataclass

import serial

from ..bounds import Range
from ..errors import NmpcKheperaError
from .protocol import MAX_LINE, Letter, ProtocolError, RefusedReply, decode_reply, encode_command, wire_time_s

log = logging.getLogger(__name__)

# What a failing port raises: pyserial's own error, the OS's, and termios's on a vanished pty.
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)
_SECONDS = Range(0.0, 10.0, "s", low_open=True)
_RETRIES = Range(0, 100, integer=True)


class LinkError(NmpcKheperaError):
    """The serial port failed, or the robot gave no valid reply after the retries."""


class LinkDegraded(LinkError):
    """The robot answers, but too late to be controlled (the real-time loop's verdict)."""


class RobotRefused(LinkError):
    """The robot answered with an error line: it got the command and refused it (not retried)."""


@dataclass(frozen=True)
class MotorState:
    """One wheel's motion controller, as ``K`` reports it.

    Attributes
    ----------
    on_target : bool
        At its position target (position mode), or at rest (speed mode).
    position_mode : bool
        Driving to a ``C`` target rather than holding a ``D`` speed.
    error : int
        Position error, pulses (0 in speed mode).
    """

    on_target: bool
    position_mode: bool
    error: int


class SerialLink:
    """A Khepera on a serial port (or the emulator's pseudo-terminal).

    Parameters
    ----------
    port : str
        Device path, e.g. ``/dev/ttyUSB0``.
    baudrate : int
        9600 … 115200.
    timeout : float
        Read and write timeout per exchange, s: a reply later than this counts as lost.
    retries : int
        Extra attempts after a garbled or missing reply.
    stop_settle_s : float
        How long :meth:`stop` may take to see both wheels at rest, s.
    """

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 0.5, retries: int = 3,
                 stop_settle_s: float = 0.5) -> None:
        if baudrate not in serial.Serial.BAUDRATES or not 9600 <= baudrate <= 115200:
            raise LinkError(f"--baud: must be a standard rate in 9600 … 115200, got {baudrate}")
        for name, value, valid in (("timeout", timeout, _SECONDS), ("stop_settle_s", stop_settle_s, _SECONDS),
                                   ("retries", retries, _RETRIES)):
            if not valid.contains(value):
                raise LinkError(f"{name}: must be {valid}, got {value!r}")
        self.port, self.baudrate, self.retries, self.stop_settle_s = port, baudrate, retries, stop_settle_s
        self.garbled = 0  # replies that failed to decode
        self.timeouts = 0  # exchanges with no reply at all
        self.refused = 0  # error replies (z,…)
        self.retried = 0  # attempts after the first one (a garbled or missing reply)
        self._pending: tuple[Letter, bytes, float] | None = None  # the request whose reply is not read yet
        self._lock = threading.RLock()  # an exchange, or a whole stop()
        self._mine = threading.local()  # per thread: the watchdog's stop does not overwrite the loop's timing
        try:
            self._serial = serial.Serial(port, baudrate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                         stopbits=serial.STOPBITS_TWO, timeout=timeout, write_timeout=timeout)
        except _PORT_ERRORS as exc:
            raise LinkError(f"serial: cannot open {port}: {exc}") from None

    def exchange(self, letter: Letter, *values: int) -> tuple[float, ...]:
        """Send one command and return the reply's fields (retrying garbled or missing replies).

        Raises :class:`RobotRefused` after the first error reply, :class:`LinkError` when the retries ran out.
        """
        with self._lock:
            self.request(letter, *values)
            fields = self._collect(early_is_zero=False)
            assert fields is not None, "a request was outstanding"
            return fields

    def request(self, letter: Letter, *values: int) -> None:
        """Write one command and return without its reply: :meth:`collect` waits for it.

        Still one request outstanding: a request first collects the reply of the one before it
        (any thread's). The loop sends the wheel command this way, so the controller's ``prepare``
        runs while the reply travels.
        """
        command = encode_command(letter, *values)
        with self._lock:
            self.collect()
            self._pending = (letter, command, time.monotonic())
            self._write(letter, command, 0)

    def collect(self) -> tuple[float, ...] | None:
        """The outstanding request's reply fields (retrying as :meth:`exchange` does); None when none is outstanding.

        :attr:`reply_time_s` is the time from the first write to the reply. When the reply had
        already arrived before the host came to collect it, it is 0: the robot was on time, and how
        early is not known.
        """
        return self._collect(early_is_zero=True)

    def _collect(self, early_is_zero: bool) -> tuple[float, ...] | None:
        """:meth:`collect`; ``early_is_zero=False`` (a synchronous exchange) times an early reply too."""
        with self._lock:
            if self._pending is None:
                return None
            letter, command, started = self._pending
            try:
                return self._await(letter, command, started, early_is_zero)
            finally:
                self._pending = None

    def _write(self, letter: Letter, command: bytes, attempt: int) -> None:
        try:
            self._serial.reset_input_buffer()  # stale input: a reply given up on, line noise
            try:
                self._serial.write(command)
                self._mine.on_wire_at = time.monotonic() + wire_time_s(command, self.baudrate)
            except serial.SerialTimeoutException:
                # pyserial also reports a write that went out but took its process past the timeout
                # (a busy host): its reply may still come, so wait for it before sending again.
                log.warning("%s: write timeout on %s (attempt %d)", self.port, letter.value, attempt + 1)
        except _PORT_ERRORS as exc:
            raise LinkError(f"serial: {self.port}: {exc}") from None

    def _await(self, letter: Letter, command: bytes, started: float, early_is_zero: bool) -> tuple[float, ...]:
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried += 1
                self._write(letter, command, attempt)
            try:
                # A pipelined reply that came while the host was busy: how early is not known.
                waiting = early_is_zero and attempt == 0 and self._serial.in_waiting > 0
                line = self._serial.read_until(b"\n", MAX_LINE + 2)
            except _PORT_ERRORS as exc:
                raise LinkError(f"serial: {self.port}: {exc}") from None
            if not line:
                self.timeouts += 1
                log.warning("%s: no reply to %s (attempt %d)", self.port, letter.value, attempt + 1)
                continue
            try:
                fields = decode_reply(line, letter)
                self._mine.reply_time_s = 0.0 if waiting else time.monotonic() - started
                return fields
            except RefusedReply as exc:
                self.refused += 1
                raise RobotRefused(f"serial: {self.port}: {exc}") from None
            except ProtocolError as exc:
                self.garbled += 1
                log.warning("%s: %s (attempt %d)", self.port, exc, attempt + 1)
        raise LinkError(f"serial: {self.port}: no valid reply to {letter.value} after {self.retries + 1} attempts")

    @property
    def reply_time_s(self) -> float:
        """How long the calling thread's last successful exchange took, first write to valid reply, s."""
        return getattr(self._mine, "reply_time_s", 0.0)

    @property
    def on_wire_at(self) -> float:
        """When the calling thread's last command had its last byte on the wire (``time.monotonic``).

        The moment it was handed to the port, plus its wire time at the baud rate (8N2).
        """
        return getattr(self._mine, "on_wire_at", 0.0)

    def set_speed(self, left: int, right: int) -> None:
        """Wheel speeds in units of 8 mm/s."""
        self.exchange(Letter.SET_SPEED, int(left), int(right))

    def read_speed(self) -> tuple[int, int]:
        """The wheel speeds the robot reports, units."""
        return _pair(self.exchange(Letter.READ_SPEED))

    def read_position(self) -> tuple[int, int]:
        """The encoder counters, pulses of 0.08 mm."""
        return _pair(self.exchange(Letter.READ_POSITION))

    def set_position(self, left: int, right: int) -> None:
        """Set the encoder counters."""
        self.exchange(Letter.SET_POSITION, int(left), int(right))

    def version(self) -> tuple[float, float]:
        """(BIOS, protocol) versions, e.g. (5.02, 5.01)."""
        bios, protocol = self.exchange(Letter.VERSION)
        return bios, protocol

    def set_led(self, led: int, state: int) -> None:
        """LED ``led`` (0 or 1) off (0), on (1) or toggled (2)."""
        self.exchange(Letter.LED, int(led), int(state))

    def read_proximity(self) -> tuple[int, ...]:
        """The 8 infrared proximity sensors, 0 (nothing near) … 1023 (touching)."""
        return _integers(self.exchange(Letter.PROXIMITY))

    def read_ambient(self) -> tuple[int, ...]:
        """The 8 infrared sensors' ambient light readings, 0 … 1023."""
        return _integers(self.exchange(Letter.AMBIENT))

    def set_target(self, left: int, right: int) -> None:
        """Drive each wheel to an encoder target, pulses, with the robot's own position control."""
        self.exchange(Letter.SET_TARGET, int(left), int(right))

    def motor_status(self) -> tuple[MotorState, MotorState]:
        """The (left, right) motion controllers' status (``K``)."""
        tl, ml, el, tr, mr, er = _integers(self.exchange(Letter.MOTOR_STATUS))
        return MotorState(tl == 1, ml == 0, el), MotorState(tr == 1, mr == 0, er)

    def stop(self) -> bool:
        """Send D,0,0 and confirm it; True when confirmed. Never raises: it runs on every way out.

        A ``d`` may be a late reply to an earlier ``D``, so it proves nothing
        alone. The robot answers in order, so an ``e`` (a letter no earlier
        request expects) to the ``E`` sent next is fresh, and shows the robot
        took the D,0,0 first. ``E`` reports the instantaneous speeds, which
        take a moment to reach 0, so the pair is repeated until they do, for
        at most ``stop_settle_s``.
        """
        give_up = time.monotonic() + self.stop_settle_s
        try:
            with self._lock:  # no other command between a D,0,0 and its confirmation
                while True:
                    self.set_speed(0, 0)
                    speeds = self.read_speed()
                    if speeds == (0, 0):
                        return True
                    if time.monotonic() > give_up:
                        log.error("%s: the robot still reports speeds %s after D,0,0", self.port, speeds)
                        return False
                    time.sleep(0.01)
        except (LinkError, ProtocolError) as exc:
            log.error("%s: could not stop the robot: %s", self.port, exc)
            return False

    def close(self) -> None:
        """Close the port."""
        try:
            self._serial.close()
        except _PORT_ERRORS as exc:
            log.info("%s: closing: %s", self.port, exc)


def _integers(fields: tuple[float, ...]) -> tuple[int, ...]:
    """An integer reply's fields (the protocol's decoder has parsed them as integers)."""
    return tuple(int(field) for field in fields)


def _pair(fields: tuple[float, ...]) -> tuple[int, int]:
    """The two fields of an integer reply (the protocol's decoder has checked their number)."""
    first, second = _integers(fields)
    return first, second
