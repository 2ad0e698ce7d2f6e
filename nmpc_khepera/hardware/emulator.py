"""A Khepera on a pseudo-terminal: answers the K-Team protocol in real time from the digital twin.

``KheperaEmulator`` opens a pty, serves it from a thread and exposes the
device path (``.port``). The twin's physics advance with the wall clock under
the last ``D`` command. Faults can be injected: dropped replies, garbled
bytes, extra delay, and a disconnect after some time.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

from ..plant.khepera import KheperaTwin
from .protocol import Letter, ProtocolError, decode_command, encode_reply

log = logging.getLogger(__name__)

#: Reply to a command the robot does not know (the K-Team firmware answers with an error line).
ERROR_REPLY = b"z,Unknown command\r\n"


@dataclass(frozen=True)
class Faults:
    """Faults to inject: probabilities per reply, seconds for delays and the disconnect."""

    drop_rate: float = 0.0
    garble_rate: float = 0.0
    extra_delay_s: float = 0.0
    disconnect_after_s: float | None = None


class KheperaEmulator:
    """Serve the protocol on a pty from a :class:`KheperaTwin`.

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(self, twin: KheperaTwin | None = None, faults: Faults | None = None, seed: int = 0,
                 version: tuple[int, int] = (5, 2)) -> None:
        self.twin = twin or KheperaTwin()
        self.faults = faults or Faults()
        self.version = version
        self._rng = np.random.default_rng(seed)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._lock = threading.Lock()  # the twin is shared with the loop reading the true pose
        self._running = False
        self._thread: threading.Thread | None = None
        self._last = time.monotonic()
        self._started = self._last
        self.replies = 0
        self.leds = {}

    def __enter__(self) -> "KheperaEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> "KheperaEmulator":
        """Start serving in a background thread."""
        self._running = True
        self._started = self._last = time.monotonic()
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
    def commanded(self) -> tuple[int, int]:
        """The last wheel command received."""
        return self.twin.commanded

    def _advance(self) -> None:
        now = time.monotonic()
        if now > self._last:
            left, right = self.twin.commanded
            self.twin.run_units(left, right, now - self._last)
            self._last = now

    def _reply(self, line: bytes) -> bytes | None:
        try:
            letter, values = decode_command(line)
        except ProtocolError:
            return ERROR_REPLY
        with self._lock:
            self._advance()
            twin = self.twin
            if letter is Letter.SET_SPEED:
                twin.commanded = (values[0], values[1])
                return encode_reply(letter)
            if letter is Letter.READ_SPEED:
                return encode_reply(letter, *twin.commanded)
            if letter is Letter.SET_POSITION:
                twin.encoders[:] = values
                return encode_reply(letter)
            if letter is Letter.READ_POSITION:
                return encode_reply(letter, *twin.read_encoders())
            if letter is Letter.VERSION:
                return encode_reply(letter, *self.version)
            if letter is Letter.LED:
                self.leds[values[0]] = values[1]
                return encode_reply(letter)
            return encode_reply(letter, *([0] * 8))  # proximity: nothing near

    def _serve(self) -> None:
        buffer = b""
        while self._running:
            if self.faults.disconnect_after_s is not None and \
                    time.monotonic() - self._started > self.faults.disconnect_after_s:
                log.info("emulator: disconnecting (injected fault)")
                self._running = False
                os.close(self._master)
                self._master = -1
                return
            ready, _, _ = select.select([self._master], [], [], 0.01)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 256)
            except OSError:
                return
            buffer += chunk
            while True:
                cut = min((i for i in (buffer.find(b"\r"), buffer.find(b"\n")) if i >= 0), default=-1)
                if cut < 0:
                    break
                line, buffer = buffer[: cut + 1], buffer[cut + 1 :]
                if line.strip(b"\r\n"):
                    self._answer(line)

    def _answer(self, line: bytes) -> None:
        reply = self._reply(line)
        if reply is None or self._rng.random() < self.faults.drop_rate:
            return
        if self._rng.random() < self.faults.garble_rate:
            garbled = bytearray(reply)
            garbled[int(self._rng.integers(0, max(len(garbled) - 2, 1)))] ^= 0x55
            reply = bytes(garbled)
        if self.faults.extra_delay_s:
            time.sleep(self.faults.extra_delay_s)
        try:
            os.write(self._master, reply)
            self.replies += 1
        except OSError:
            self._running = False
