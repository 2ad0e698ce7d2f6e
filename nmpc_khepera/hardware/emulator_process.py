"""The emulated Khepera in its own process: the robot's timing is not the host's GIL.

:class:`EmulatorProcess` runs a :class:`~nmpc_khepera.hardware.emulator.KheperaEmulator`
(wire time modelled at ``baudrate``) in a child process started with the
"spawn" method, so no CasADi or thread state is forked. The child opens the
pseudo-terminal and reports its path (:attr:`EmulatorProcess.port`); the host
opens it with :class:`~nmpc_khepera.hardware.link.SerialLink` as it would a robot.

What the host may read of the robot's side:

* :meth:`~EmulatorProcess.true_pose` and :meth:`~EmulatorProcess.touching`
  from shared memory, which a thread of the child refreshes every
  :data:`PUBLISH_PERIOD_S` (about 1 kHz, at most about a millisecond old):
  a read takes a few microseconds and never waits for the child's serving;
* :meth:`~EmulatorProcess.received` (the receive log, with its stamps) and
  :meth:`~EmulatorProcess.commanded`, asked for over a pipe. The stamps are
  ``time.monotonic()``, system-wide on Linux, so they compare with the host's own.

The child does not run the host's main module (what "spawn" does by
default): it needs only this package, so it starts in about a second even
under the ``nmpc-khepera`` script, and from any script, guarded or not.

The child ignores SIGINT (Ctrl-C in a terminal reaches the whole process
group; the host decides, and closes it) and ends by itself when the host
dies (its pipe reaches end of file, or its parent process changes).
:meth:`~EmulatorProcess.close` asks it to stop, then terminates it, then kills it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
import types
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import ProblemError
from ..estimation.camera import CameraModel, SyntheticCamera
from ..estimation.frames import Frame, PassiveFrames, SyntheticFrames
from ..plant.khepera import KheperaTwin
from ..problem import TwinSettings, WheelPiSettings
from ..world import Arena, Obstacle
from .emulator import BAUDRATES, Faults, KheperaEmulator, Received
from .link import LinkError

log = logging.getLogger(__name__)

#: How often the child publishes the true pose, s (≥ 500 Hz).
PUBLISH_PERIOD_S = 0.001
#: How long the child may take to start (imports, pty) before :meth:`EmulatorProcess.start` gives up, s.
START_TIMEOUT_S = 20.0
#: How long a request over the pipe may take, s.
REQUEST_TIMEOUT_S = 5.0
#: How often the child checks that its parent still lives, s.
_PARENT_POLL_S = 0.1
#: Layout of the shared memory: the publication time (monotonic, s), x, y, θ, touching (0 or 1).
_TIME, _POSE, _TOUCHING, _SLOTS = 0, slice(1, 4), 4, 5


class EmulatorProcess:
    """A :class:`KheperaEmulator` serving its pseudo-terminal from a child process.

    Use as a context manager, or call :meth:`start` and :meth:`close`.

    Parameters
    ----------
    twin_settings : TwinSettings
        The twin's physics (``Problem.twin``).
    axle_length : float
        Wheel separation, m.
    x0 : sequence of 3 floats
        The robot's initial pose (x, y, θ), m, m, rad.
    seed : int
        Seed of the twin, the sensor noise and the fault draws.
    faults : Faults, optional
        Faults to inject; none by default.
    baudrate : int or None
        The wire time modelled, one of :data:`~nmpc_khepera.hardware.emulator.BAUDRATES`; None for none.
    arena : Arena, optional
        The walls (a physical contact, and what ``N`` sees); None for an open table.
    wheel_pi : WheelPiSettings, optional
        Passed to the twin.
    camera : CameraModel, optional
        An overhead synthetic camera in the child, rendering the true pose at ``fps`` frames/s
        into shared memory (:meth:`frames`): the host's GIL and core are left to the loop.
    fps : float
        The camera's frame rate, frames/s.
    obstacles : sequence of Obstacle
        The obstacles on the table (a physical contact, what ``N`` sees, and drawn by the camera).

    Attributes
    ----------
    port : str
        The pseudo-terminal's path, opened by the child ("" until :meth:`start`).
    baudrate : int or None
        The rate the wire time is modelled at.
    """

    def __init__(self, twin_settings: TwinSettings, axle_length: float, x0, seed: int = 0,
                 faults: Faults | None = None, baudrate: int | None = 115200, arena: Arena | None = None,
                 wheel_pi: WheelPiSettings | None = None, camera: CameraModel | None = None,
                 fps: float = 100.0, obstacles: Sequence[Obstacle] = ()) -> None:
        if baudrate is not None and baudrate not in BAUDRATES:
            raise ProblemError(f"baudrate: must be one of {', '.join(map(str, BAUDRATES))} or None, got {baudrate!r}")
        pose = tuple(float(v) for v in np.asarray(x0, dtype=float).reshape(-1))
        if len(pose) != 3:
            raise ProblemError(f"x0: expected 3 values (x, y, θ), got {len(pose)}")
        self.baudrate = baudrate
        self.port = ""
        if not (math.isfinite(fps) and 0 < fps <= 1000):
            raise ProblemError(f"fps: must be in (0, 1000] frames/s, got {fps!r}")
        context = multiprocessing.get_context("spawn")
        self._context = context
        self._frames = _FrameBuffers(context, camera.width, camera.height) if camera is not None else None
        self._spec = (twin_settings, float(axle_length), pose, int(seed), faults or Faults(), baudrate, arena,
                      wheel_pi, camera, float(fps), self._frames, tuple(obstacles))
        self._shared = context.Array("d", _SLOTS)  # with its own lock
        self._values = self._shared.get_obj()
        self._values[_POSE] = list(pose)
        self._process: Any = None  # a SpawnProcess once started
        self._conn: multiprocessing.connection.Connection | None = None
        self._pipe_lock = threading.Lock()  # one request at a time over the pipe
        self._closed = False
        self._final: tuple[list[Received], tuple[int, int]] | None = None  # the log and command at close
        self._last = np.array(pose)

    def __enter__(self) -> "EmulatorProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def process(self):
        """The child process (a ``multiprocessing`` process), None before :meth:`start`."""
        return self._process

    def start(self) -> "EmulatorProcess":
        """Start the child and wait until it serves its pty; :class:`LinkError` if it cannot within 20 s."""
        if self._process is not None:
            raise RuntimeError("EmulatorProcess: already started")
        parent, child = self._context.Pipe()
        self._conn = parent
        self._process = self._context.Process(target=_child_main, name="khepera-emulator", daemon=True,
                                              args=(child, self._shared, os.getpid(), self._spec))
        # The child starts with SIGINT blocked (the mask is inherited), so a Ctrl-C during its imports does not
        # reach it; the host's pending one is delivered when the mask is restored.
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            with _without_main_module():
                self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        child.close()
        try:
            self.port = self._await_ready()
        except BaseException:
            self.close()
            raise
        log.info("emulator process %d serving %s", self._process.pid, self.port)
        return self

    def _await_ready(self) -> str:
        assert self._conn is not None and self._process is not None, "started"
        give_up = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < give_up:
            try:
                if self._conn.poll(0.05):
                    kind, value = self._conn.recv()
                    if kind == "ready":
                        return value
                    raise LinkError(f"emulator process: failed to start: {value}")
            except EOFError:
                pass  # the child is gone: its exit code says more
            if not self._process.is_alive():
                raise LinkError(f"emulator process: exited with code {self._process.exitcode} before serving")
        raise LinkError(f"emulator process: not serving after {START_TIMEOUT_S:g} s")

    def close(self) -> None:
        """Stop the child (asked, then terminated after 0.5 s, then killed after 1 s), join it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        process, conn = self._process, self._conn
        if process is None:
            return
        # Asked first (its last log comes back), unless another thread's request holds the pipe.
        if conn is not None and process.is_alive() and self._pipe_lock.acquire(timeout=0.5):
            try:
                conn.send(("close",))
                if conn.poll(0.5):
                    kind, value = conn.recv()
                    if kind == "ok":
                        self._final = value
            except (OSError, EOFError, ValueError) as exc:
                log.debug("emulator process: close request: %s", exc)
            finally:
                self._pipe_lock.release()
            process.join(0.5)
        if process.is_alive():
            process.terminate()
            process.join(1.0)
        if process.is_alive():
            process.kill()
        process.join()
        if conn is not None:
            conn.close()
        self._last = np.array(self._values[_POSE])  # no writer left: read without the lock
        if process.exitcode not in (0, None):
            log.info("emulator process: exit code %s", process.exitcode)

    def true_pose(self) -> np.ndarray:
        """The robot's true pose (x, y, θ) now (published at most about a millisecond ago); shared memory only."""
        if self._closed:
            return self._last.copy()
        return np.array(self._snapshot()[_POSE])

    def frames(self) -> "SharedFrames":
        """The child's camera as a :class:`~nmpc_khepera.interfaces.FrameSource` (with ``camera=`` only)."""
        if self._frames is None:
            raise RuntimeError("EmulatorProcess: made without a camera")
        return SharedFrames(self._frames, self._spec[9])

    def touching(self) -> bool:
        """Whether the body was at a wall or an obstacle when the pose was last published."""
        return bool(self._snapshot()[_TOUCHING])

    def published_at(self) -> float:
        """When the pose was last published, ``time.monotonic()`` s (0 before the child published)."""
        return float(self._snapshot()[_TIME])

    def _snapshot(self) -> list[float]:
        """The shared slots, read under their lock (after close, without: no writer is left)."""
        if self._closed:
            return [float(v) for v in self._values]
        lock = self._shared.get_lock()
        if not lock.acquire(timeout=0.1):  # only a child killed while publishing holds it for ever
            raise LinkError("emulator process: its shared pose is locked (the child died while publishing?)")
        try:
            return [float(v) for v in self._values]
        finally:
            lock.release()

    def received(self) -> list[Received]:
        """The child's receive log, oldest first, with its stamps (``time.monotonic``); the final one after close."""
        return self._request("received")

    def commanded(self) -> tuple[int, int]:
        """The last wheel command the robot received (the final one after close)."""
        return self._request("commanded")

    def _request(self, what: str) -> Any:
        if self._closed or self._conn is None:
            if self._final is None:
                raise LinkError(f"emulator process: {what}: not running, and no final record")
            return self._final[0] if what == "received" else self._final[1]
        with self._pipe_lock:
            try:
                self._conn.send((what,))
                if not self._conn.poll(REQUEST_TIMEOUT_S):
                    raise LinkError(f"emulator process: no answer to {what!r} within {REQUEST_TIMEOUT_S:g} s")
                kind, value = self._conn.recv()
            except (OSError, EOFError) as exc:
                raise LinkError(f"emulator process: {what}: {exc or 'the child is gone'}") from None
        if kind != "ok":
            raise LinkError(f"emulator process: {what}: {value}")
        return value


_MAIN_LOCK = threading.Lock()


@contextlib.contextmanager
def _without_main_module():
    """While a child is spawned, hide the host's ``__main__`` so the child does not re-run it.

    "spawn" re-imports the parent's main module in the child (to unpickle what
    it defines); the child's target and arguments live in this package, so it
    needs none of it. Re-running it costs the ``nmpc-khepera`` script's whole
    import (seconds) and fails for a script without a ``__main__`` guard or
    read from stdin. A bare module stands in for the few milliseconds of
    ``Process.start``.
    """
    with _MAIN_LOCK:
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            yield
        finally:
            if main is not None:
                sys.modules["__main__"] = main


def _child_main(conn: multiprocessing.connection.Connection, shared, parent_pid: int, spec: tuple) -> None:
    """The child: serve the emulator, publish its pose, answer the host's requests until told, or orphaned."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the host owns Ctrl-C and closes us
    twin_settings, axle_length, x0, seed, faults, baudrate, arena, wheel_pi, camera, fps, buffers, obstacles = spec
    try:
        twin = KheperaTwin(twin_settings, axle_length, seed, wheel_pi, arena=arena, obstacles=obstacles)
        twin.reset(x0)
        emulator = KheperaEmulator(twin, faults, seed, baudrate=baudrate).start()
        renderer = None if camera is None else \
            _RenderingToShared(emulator.true_pose, SyntheticCamera(model=camera, seed=seed, obstacles=obstacles), fps,
                               buffers).start()
    except Exception as exc:  # reported to the host as one line
        conn.send(("error", " ".join(f"{type(exc).__name__}: {exc}".split())))
        return
    stop = threading.Event()
    _publish_once(emulator, shared)
    publisher = threading.Thread(target=_publish, args=(emulator, shared, stop), name="pose-publisher", daemon=True)
    publisher.start()
    try:
        conn.send(("ready", emulator.port))
        while os.getppid() == parent_pid:
            if not conn.poll(_PARENT_POLL_S):
                continue
            (what,) = conn.recv()
            if what == "received":
                conn.send(("ok", emulator.received))
            elif what == "commanded":
                conn.send(("ok", emulator.commanded))
            elif what == "close":
                conn.send(("ok", (emulator.received, emulator.commanded)))
                break
            else:
                conn.send(("error", f"unknown request {what!r}"))
    except (EOFError, OSError):
        pass  # the host is gone
    finally:
        stop.set()
        publisher.join(1.0)
        if renderer is not None:
            renderer.close()
        emulator.close()


class _FrameBuffers:
    """Two image slots in shared memory and a header under a lock: sequence number, and per slot its stamp and index.

    The writer fills the slot the reader is not using (sequence + 1, mod 2), then bumps the sequence;
    the reader copies the newest slot and checks the sequence did not move by two meanwhile (a seqlock).
    """

    def __init__(self, context, width: int, height: int) -> None:
        self.shape = (height, width)
        self.images = context.RawArray("B", 2 * width * height)
        self.header = context.Array("d", 5)  # sequence, (captured_at, index) for slot 0 and slot 1

    def slot(self, which: int) -> np.ndarray:
        size = self.shape[0] * self.shape[1]
        flat = np.frombuffer(self.images, dtype=np.uint8)
        return flat[which * size : (which + 1) * size].reshape(self.shape)


class _RenderingToShared(SyntheticFrames):
    """The child's camera thread: each rendered frame goes into the shared slots, not a local one."""

    def __init__(self, pose_at, camera: SyntheticCamera, fps: float, buffers: _FrameBuffers) -> None:
        super().__init__(pose_at, camera, fps)
        self.buffers = buffers

    def _publish(self, frame: Frame) -> None:
        header = self.buffers.header
        sequence = int(header[0])
        which = (sequence + 1) % 2
        self.buffers.slot(which)[:] = frame.image
        with header.get_lock():
            header[1 + 2 * which], header[2 + 2 * which] = frame.captured_at, frame.index
            header[0] = sequence + 1
        self.captured += 1


class SharedFrames(PassiveFrames):
    """The emulator process's synthetic camera read from shared memory: a ``FrameSource``.

    The child renders from its start; ``start`` and ``close`` have nothing to do. ``dropped``
    counts frames rendered that nobody took (the newest always wins).
    """

    def __init__(self, buffers: _FrameBuffers, fps: float) -> None:
        super().__init__()
        self._buffers, self.fps = buffers, fps
        self._seen = 0

    def latest(self) -> Frame | None:
        """A copy of the newest frame, or None when none arrived since the last call."""
        header = self._buffers.header
        for _ in range(3):  # a copy overtaken by two new frames is retried
            with header.get_lock():
                sequence = int(header[0])
            if sequence == self._seen:
                return None
            which = sequence % 2
            image = self._buffers.slot(which).copy()
            with header.get_lock():
                now, captured_at, index = int(header[0]), header[1 + 2 * which], int(header[2 + 2 * which])
            if now - sequence < 2:
                self.dropped += max(sequence - self._seen - 1, 0)
                self._seen = sequence
                self.delivered += 1
                return Frame(image, captured_at, index)
        return None


def _publish_once(emulator: KheperaEmulator, shared) -> None:
    at = time.monotonic()
    pose = emulator.true_pose()
    values = (at, float(pose[0]), float(pose[1]), float(pose[2]), float(emulator.touching))
    with shared.get_lock():
        shared.get_obj()[:] = values


def _publish(emulator: KheperaEmulator, shared, stop: threading.Event) -> None:
    """Publish the true pose every :data:`PUBLISH_PERIOD_S` (on a fixed schedule) until ``stop``."""
    due = time.monotonic()
    while True:
        due = max(due + PUBLISH_PERIOD_S, time.monotonic() - PUBLISH_PERIOD_S)  # late: no burst to catch up
        if stop.wait(max(due - time.monotonic(), 0.0)):
            return
        _publish_once(emulator, shared)
