"""The serial link to a Khepera (pyserial): one locked command/reply exchange at a time.

8 data bits, no parity, 2 stop bits, a configurable baud rate, read and write
timeouts. Each exchange flushes the input first, checks the reply's letter
and fields, and retries a bounded number of times; garbled or missing replies
are counted. ``stop()`` sends ``D,0,0``: the robot keeps its last speed
forever, so every way out of a loop must call it.
"""

from __future__ import annotations

import logging
import termios
import threading

import serial

from ..errors import NmpcKheperaError
from .protocol import MAX_LINE, Letter, ProtocolError, decode_reply, encode_command

log = logging.getLogger(__name__)

# What a failing port raises: pyserial's own error, the OS's, and termios's on a vanished pty.
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)


class LinkError(NmpcKheperaError):
    """The serial port failed, or the robot gave no valid reply after the retries."""


class SerialLink:
    """A Khepera on a serial port (or the emulator's pseudo-terminal).

    Parameters
    ----------
    port : str
        Device path, e.g. ``/dev/ttyUSB0``.
    baudrate : int
        9600 … 115200.
    timeout : float
        Read and write timeout per exchange, s.
    retries : int
        Extra attempts after a garbled or missing reply.
    """

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 0.1, retries: int = 3) -> None:
        if baudrate not in serial.Serial.BAUDRATES or not 9600 <= baudrate <= 115200:
            raise LinkError(f"--baud: must be a standard rate in 9600 … 115200, got {baudrate}")
        self.port, self.retries = port, retries
        self.garbled = 0  # replies that failed to decode
        self.timeouts = 0  # exchanges with no reply at all
        self._lock = threading.Lock()
        try:
            self._serial = serial.Serial(port, baudrate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                         stopbits=serial.STOPBITS_TWO, timeout=timeout, write_timeout=timeout)
        except _PORT_ERRORS as exc:
            raise LinkError(f"serial: cannot open {port}: {exc}") from None

    def exchange(self, letter: Letter, *values: int) -> tuple[int, ...]:
        """Send one command and return the reply's fields (retrying garbled or missing replies)."""
        command = encode_command(letter, *values)
        with self._lock:
            for attempt in range(self.retries + 1):
                try:
                    self._serial.reset_input_buffer()
                    self._serial.write(command)
                    line = self._serial.read_until(b"\n", MAX_LINE + 2)
                except serial.SerialTimeoutException:
                    # pyserial also reports a write that went out but took its process past the timeout
                    # (a busy host): the commands are idempotent, so retry like a missing reply.
                    self.timeouts += 1
                    log.warning("%s: write timeout on %s (attempt %d)", self.port, letter.value, attempt + 1)
                    continue
                except _PORT_ERRORS as exc:
                    raise LinkError(f"serial: {self.port}: {exc}") from None
                if not line:
                    self.timeouts += 1
                    log.warning("%s: no reply to %s (attempt %d)", self.port, letter.value, attempt + 1)
                    continue
                try:
                    return decode_reply(line, letter)
                except ProtocolError as exc:
                    self.garbled += 1
                    log.warning("%s: %s (attempt %d)", self.port, exc, attempt + 1)
        raise LinkError(f"serial: {self.port}: no valid reply to {letter.value} after {self.retries + 1} attempts")

    def set_speed(self, left: int, right: int) -> None:
        """Wheel speeds in units of 8 mm/s."""
        self.exchange(Letter.SET_SPEED, int(left), int(right))

    def read_speed(self) -> tuple[int, int]:
        """The wheel speeds the robot reports, units."""
        return self.exchange(Letter.READ_SPEED)

    def read_position(self) -> tuple[int, int]:
        """The encoder counters, pulses of 0.08 mm."""
        return self.exchange(Letter.READ_POSITION)

    def set_position(self, left: int, right: int) -> None:
        """Set the encoder counters."""
        self.exchange(Letter.SET_POSITION, int(left), int(right))

    def version(self) -> tuple[int, int]:
        """(BIOS, protocol) versions."""
        return self.exchange(Letter.VERSION)

    def stop(self) -> bool:
        """Send D,0,0; True when the robot acknowledged it. Never raises: it runs on every way out."""
        try:
            self.set_speed(0, 0)
            return True
        except (LinkError, ProtocolError) as exc:
            log.error("%s: could not stop the robot: %s", self.port, exc)
            return False

    def close(self) -> None:
        """Close the port."""
        try:
            self._serial.close()
        except _PORT_ERRORS as exc:
            log.info("%s: closing: %s", self.port, exc)
