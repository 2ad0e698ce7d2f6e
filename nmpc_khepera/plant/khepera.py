"""The Khepera digital twin (``--plant khepera``): what the ideal unicycle leaves out.

* Wheel commands are integers of 8 mm/s, |u| ≤ 127 (optionally dithered
  between neighbours within the sample, see :mod:`nmpc_khepera.hardware.dithering`).
* The wheels follow the dynamic model of :mod:`nmpc_khepera.model`
  (:class:`~nmpc_khepera.model.DynamicModel`, its exact hybrid step): per
  wheel a gain, a first-order lag, dry friction (a dead zone) and stiction (a
  break-away threshold), ``twin.motors``.
* Encoder counts, 0.08 mm of wheel travel per pulse, read with optional noise.
* A camera noise model: Gaussian noise on (x, y, θ), latency and dropped frames.
* The world: the arena's walls and the obstacles are a physical contact after
  every physics substep (:func:`nmpc_khepera.world.contact`), and what the IR
  proximity sensors see (:func:`nmpc_khepera.world.proximity`).

``apply`` reports as the applied wheel speeds the integer commands the robot
received, averaged over the sample and converted to m/s (127 units at most,
after rounding, dithering or the wheel PI loops): what the host sends, and
what ``run`` can log on the real robot. What the wheels then do (gain, lag,
friction) is the plant's response, as the mismatch is for the ideal plant.

The defaults are deliberately mild, documented guesses for a Khepera I on a
smooth table; every one is a ``twin.<field>`` setting. Everything random
draws from one seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from ..command import Command
from ..fastcall import FastFunction
from ..hardware.actuation import Actuation
from ..model import AXLE_LENGTH_M, ENCODER_PULSE_M, DynamicModel, UnicycleModel, wrap_angle
from ..problem import TwinSettings, WheelPiSettings
from ..world import Arena, Obstacle, contact, proximity
from .base import Applied


class KheperaTwin:
    """The digital twin; ``apply(command, dt)`` like the ideal plant, plus ``measure()`` and encoders."""

    measures: ClassVar[bool] = True

    def __init__(self, settings: TwinSettings | None = None, axle_length: float = AXLE_LENGTH_M,
                 seed: int | None = 0, wheel_pi: WheelPiSettings | None = None, arena: Arena | None = None,
                 obstacles: Sequence[Obstacle] = ()) -> None:
        self.settings = settings or TwinSettings()
        #: The walls (``Problem.arena``), None for an open table.
        self.arena = arena
        #: The obstacles on the table (``Problem.obstacles``).
        self.obstacles = tuple(obstacles)
        #: Whether the last physics substep ended with the body at a wall or an obstacle.
        self.touching = False
        # The host's actuation (the PI loops are its inner loop), simulated here with the sample it runs in.
        command_time = self.settings.command_time_s if self.settings.dithering else None
        self.actuation = Actuation(axle_length, wheel_pi, command_time)
        self._wheels = _TwinWheels(self)
        self.model = UnicycleModel(axle_length)
        self._step = FastFunction(DynamicModel(self.settings.motors, axle_length).truth_step)
        self._rng = np.random.default_rng(seed)
        self.reset((0.0, 0.0, 0.0))

    def reset(self, x0) -> np.ndarray:
        """Place the robot at ``x0`` at rest; encoders at zero."""
        self.state = np.asarray(x0, dtype=float).copy()
        self.wheels = np.zeros(2)  # actual wheel speeds, m/s
        self.encoders = np.zeros(2)  # pulses (fractional; the protocol reports the integer part)
        self.commanded = (0, 0)
        self.time = 0.0
        self.touching = False
        self.actuation.reset(self._wheels)
        self._history = [(0.0, self.state.copy())]
        return self.state.copy()

    def apply(self, command: Command, dt: float) -> Applied:
        """Command (v, ω) for ``dt`` seconds through the integer, lagging, frictional wheels.

        The integer commands come from the same :class:`~nmpc_khepera.hardware.actuation.Actuation`
        as on the robot (rounding, dithering or the wheel PI). Returns the new pose and the mean
        integer commands sent over the sample, in m/s.
        """
        self.actuation.begin(command, self.time + dt, self._wheels)
        sent = self.actuation.complete(self._wheels)
        return Applied(self.state.copy(), Actuation.mean_wheel_speeds(sent))

    def run_units(self, left: int, right: int, duration: float) -> None:
        """Hold integer wheel commands for ``duration`` seconds (what the serial link does).

        Each substep ends with :meth:`held` (the walls and obstacles): a body at
        a wall or an obstacle is held there while its wheels keep their speeds
        (they slip: the encoders keep counting) and the heading still turns;
        ``touching`` tells whether the last substep ended at one.
        """
        s = self.settings
        self.commanded = (int(left), int(right))
        steps = max(int(math.ceil(duration / s.substep_s - 1e-9)), 1)
        h = duration / steps
        z = np.concatenate([self.state, self.wheels])
        units = (float(left), float(right))
        for _ in range(steps):
            z, travel = self._step(z, units, h)
            z = self.held(z)
            self.state, self.wheels = z[:3].copy(), z[3:].copy()
            self.encoders += travel / ENCODER_PULSE_M
            self.time += h
            self._history.append((self.time, self.state.copy()))
        # Keep one latency's worth of history (and a margin) for the camera.
        horizon = self.time - s.camera_latency_s - 1.0
        while len(self._history) > 2 and self._history[1][0] < horizon:
            self._history.pop(0)

    def held(self, z: np.ndarray) -> np.ndarray:
        """The physics state ``z`` (pose, then wheel speeds) with the pose held by the walls and obstacles.

        :func:`nmpc_khepera.world.contact` with ``arena`` and ``obstacles``; sets ``touching``. The
        wheel speeds are left as they are (the wheels slip). ``z`` itself is not changed.
        """
        z = np.array(z, dtype=float)
        z[:3], self.touching = contact(self.arena, z[:3], obstacles=self.obstacles)
        return z

    def read_encoders(self) -> tuple[int, int]:
        """The encoder counts as the robot reports them: whole pulses, plus ``twin.encoder_sigma_pulses`` of noise."""
        sigma = self.settings.encoder_sigma_pulses
        noise = self._rng.normal(0.0, sigma, 2) if sigma else 0
        left, right = np.floor(self.encoders + noise)
        return int(left), int(right)

    def proximity(self, rng: np.random.Generator | None = None) -> tuple[int, ...]:
        """The 8 IR proximity readings (``N``, 0 – 1023) at the true pose: :func:`nmpc_khepera.world.proximity`.

        The walls and the obstacles; ``rng`` draws the readings' noise (none without it).
        """
        return proximity(self.arena, self.state, rng, obstacles=self.obstacles)

    def true_pose(self) -> np.ndarray:
        """The pose now."""
        return self.state.copy()

    def clock(self) -> float:
        """The twin's simulated time, s."""
        return self.time

    @property
    def camera_latency_s(self) -> float:
        """How old a measurement is: ``twin.camera_latency_s``."""
        return self.settings.camera_latency_s

    @property
    def camera_sigmas(self) -> tuple[float, float]:
        """The camera's noise σ, (position m, heading rad): ``twin.camera_sigma_m``, ``twin.camera_sigma_rad``."""
        return self.settings.camera_sigma_m, self.settings.camera_sigma_rad

    def measure(self) -> np.ndarray | None:
        """A camera measurement of the pose ``camera_latency_s`` ago, or None for a dropped frame."""
        s = self.settings
        if self._rng.random() < s.camera_drop_rate:
            return None
        when = self.time - s.camera_latency_s
        times = np.array([t for t, _ in self._history])
        index = int(np.clip(np.searchsorted(times, when), 0, len(times) - 1))
        pose = self._history[index][1].copy()
        pose += self._rng.normal(0.0, [s.camera_sigma_m, s.camera_sigma_m, s.camera_sigma_rad])
        pose[2] = wrap_angle(pose[2])  # a detector reports headings in (−π, π]
        return pose


class _TwinWheels:
    """The twin's motors as :class:`~nmpc_khepera.hardware.actuation.Wheels`, in the twin's simulated time."""

    def __init__(self, twin: KheperaTwin) -> None:
        self.twin = twin

    def now(self) -> float:
        return self.twin.time

    def send(self, left: int, right: int) -> None:
        self.twin.commanded = (int(left), int(right))

    def read_encoders(self) -> tuple[int, int]:
        return self.twin.read_encoders()

    def hold_until(self, t: float) -> float:
        ready = self.twin.time
        if t - ready > 1e-12:
            self.twin.run_units(*self.twin.commanded, t - ready)
        return ready
