"""The Problem: everything that defines one closed-loop run, validated.

A problem is a frozen dataclass. Problems live one per file in the
repository's ``problems/`` folder (``PROBLEM = Problem(...)``), are found by
their file stem, and are changed by typed settings addressed by dotted path
(:func:`with_settings`); ``--set KEY=VALUE`` text becomes such settings in
:mod:`nmpc_khepera.settings_text` (docs/design.md §4).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from .bounds import HEADING_RAD, MAX_SAMPLE_S, MAX_WEIGHT, MIN_SAMPLE_S, WORLD_M, bounded, check_ranges
from .catalog import Catalog
from .errors import ProblemError, UnknownNameError
from .model import AXLE_LENGTH_M, MAX_WHEEL_SPEED_M_S, Motors
from .references import Reference, make_reference
from .settings_text import OPEN_SECTIONS, coerce, parse_assignments
from .world import BODY_RADIUS_M, Arena, Obstacle

Vector = tuple[float, ...]
#: A ``controller.<param>`` value: checked and converted by the controller's ``Params``.
ControllerValue = bool | int | float | str | Vector | enum.Enum
#: A ``solver.<option>`` value, passed to the solver as is.
SolverOption = bool | int | float | str

#: Longest run accepted: 10⁶ samples (2.8 h at 10 ms). ``simulate`` with its figures peaks at about 0.2 GB
#: plus 0.8 kB per sample (measured: 180 MB at 10⁴ samples, 250 MB at 10⁵), so the longest run stays near 1 GB.
MAX_STEPS = 1_000_000
#: Longest prediction horizon Np: 200 steps (2 s at 10 ms, 20 s at 0.1 s). The condensed matrices grow as Np²
#: (the closed-form LMPC's F is 3·Np × 2·Np: 2 MB at 200) and CasADi's symbolic OCP as Np. Measured at the
#: limit (Np = 200, Nc = 199): lmpc-thetaref generates its step in about a minute with a 1.2 GB peak,
#: nmpc-rti in 8 s with 0.26 GB.
MAX_HORIZON = 200
#: Longest run in simulated time, s (a day).
MAX_DURATION_S = 86_400.0


class PlantKind(enum.Enum):
    """Which plant the loop drives."""

    IDEAL = "ideal"  # the continuous unicycle, integrated exactly
    KHEPERA = "khepera"  # the digital twin: integer wheels, lag, friction, camera noise (see plant/khepera.py)


class TwinCamera(enum.Enum):
    """What the twin's camera gives the EKF (``twin.camera``)."""

    MODEL = "model"  # the truth plus Gaussian noise, latency and drops (twin.camera_*): fast, for sweeps
    RENDERED = "rendered"  # frames of the synthetic camera read by the thesis detector, as `run --emulate` sees


def _finite_vector(name: str, values: Iterable[float], lengths: tuple[int, ...], what: str) -> Vector:
    vector = tuple(float(v) for v in values)
    if len(vector) not in lengths:
        raise ProblemError(f"{name}: expected {what}, got {len(vector)} number(s)")
    if not all(math.isfinite(v) for v in vector):
        raise ProblemError(f"{name}: every value must be finite, got {vector}")
    return vector


@dataclass(frozen=True)
class Horizon:
    """Prediction horizon Np and control horizon Nc; û holds Nc + 1 inputs.

    ``dt`` is the controller's prediction step in s; ``None`` means the loop's
    sample time.
    """

    Np: int = bounded(6, 1, MAX_HORIZON, integer=True)
    Nc: int = bounded(5, 0, MAX_HORIZON - 1, integer=True)
    dt: float | None = bounded(None, MIN_SAMPLE_S, MAX_SAMPLE_S, "s (or none for the loop's dt)")

    def __post_init__(self) -> None:
        check_ranges(self, "horizon.")
        if not self.Nc <= self.Np - 1:
            raise ProblemError(f"horizon.Nc: must be an integer with 0 ≤ Nc ≤ Np − 1 = {self.Np - 1}, got {self.Nc}")


@dataclass(frozen=True)
class Weights:
    """Cost weights, in SI units.

    Q
        State-error weights (Qx, Qy, Qθ): 3 numbers for every horizon step, or
        3·Np numbers ordered step by step (step 1's three, then step 2's, …).
    Lambda
        Input weights (Λv, Λω): 2 numbers for every input of û, or 2·(Nc+1).
    R
        Input-increment weights (Rv, Rω) on û's successive differences
        u(k) − u(k−1), u(k+1) − u(k), … (thesis App. A.4); zero gives the
        thesis's J1.
    """

    Q: Vector = bounded((1e8, 1e8, 100.0), 0.0, MAX_WEIGHT)
    Lambda: Vector = bounded((1.0, 1e-6), 0.0, MAX_WEIGHT)
    R: Vector = bounded((0.0, 0.0), 0.0, MAX_WEIGHT)

    def __post_init__(self) -> None:
        for name in ("Q", "Lambda", "R"):
            values = getattr(self, name)
            if isinstance(values, (int, float)):
                values = (values,)
            vector = tuple(float(v) for v in values)
            if len(vector) > 3 * MAX_HORIZON:
                raise ProblemError(f"weights.{name}: at most {3 * MAX_HORIZON} numbers, got {len(vector)}")
            object.__setattr__(self, name, vector)
        check_ranges(self, "weights.")
        _finite_vector("weights.R", self.R, (2,), "2 numbers (Rv, Rω)")


@dataclass(frozen=True)
class Limits:
    """The controllers' wheel constraint |V_l|, |V_r| ≤ wheel_speed (m/s), not the actuator's.

    Constrained controllers (``lmpc-qp``, the NMPCs) respect it; the plants
    saturate at the actuator's own 127 units (``ideal.saturate``, the twin).
    """

    #: Above the actuator's 1.016 m/s only for the thesis's unsaturated studies; 10 m/s is no robot's.
    wheel_speed: float = bounded(MAX_WHEEL_SPEED_M_S, 0.0, 10.0, "m/s", low_open=True)

    def __post_init__(self) -> None:
        check_ranges(self, "limits.")


@dataclass(frozen=True)
class ModelSettings:
    """Physical model parameters."""

    axle_length: float = bounded(AXLE_LENGTH_M, 0.01, 1.0, "m")
    #: What the controllers believe of the motors (``nmpc-dyn``); ``model.motors=FILE`` loads a parameter file.
    motors: Motors = Motors()

    def __post_init__(self) -> None:
        check_ranges(self, "model.")


@dataclass(frozen=True)
class Mismatch:
    """Plant–model mismatch: the plant applies (v_gain·v, ω + omega_bias) for a command (v, ω)."""

    omega_bias: float = bounded(0.0, -10.0, 10.0, "rad/s")
    v_gain: float = bounded(1.0, 0.0, 10.0, low_open=True)

    def __post_init__(self) -> None:
        check_ranges(self, "mismatch.")


@dataclass(frozen=True)
class IdealSettings:
    """The ideal plant (``plant/ideal.py``): ``saturate`` clips each wheel at the actuator's 127 units (1.016 m/s).

    The thesis problems turn it off to reproduce the thesis's unconstrained simulation.
    """

    saturate: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.saturate, bool):
            raise ProblemError(f"ideal.saturate: must be true or false, got {self.saturate!r}")


@dataclass(frozen=True)
class TwinSettings:
    """Physics and sensing of the Khepera twin (``plant/khepera.py``); SI units, wheel commands in protocol units.

    ``motors`` is the twin's ground truth (``twin.motors.left.gain=0.9``, or a
    whole file written by ``nmpc-khepera identify``: ``twin.motors=motors.json``).
    """

    motors: Motors = Motors()
    dithering: bool = False
    #: A serial exchange at 9600 baud takes about 15 ms; a second would be a broken link.
    command_time_s: float = bounded(0.001, 0.0, 1.0, "s", low_open=True)
    substep_s: float = bounded(0.002, 1e-5, 0.1, "s")
    encoder_sigma_pulses: float = bounded(0.0, 0.0, 100.0, "pulses")
    camera_sigma_m: float = bounded(0.001, 0.0, 0.1, "m")
    camera_sigma_rad: float = bounded(0.02, 0.0, math.pi, "rad")
    camera_latency_s: float = bounded(0.0, 0.0, 1.0, "s")
    camera_drop_rate: float = bounded(0.0, 0.0, 1.0, high_open=True)
    #: ``rendered``: every sample renders a frame of the twin (the camera placed to see the problem) and the
    #: thesis detector reads it; the camera_* noise settings are then the detector's, not drawn.
    camera: TwinCamera = TwinCamera.MODEL

    def __post_init__(self) -> None:
        check_ranges(self, "twin.")


@dataclass(frozen=True)
class WheelPiSettings:
    """Per-wheel PI speed loops on the encoders (``hardware/wheel_pi.py``), in the inner loop of each sample.

    Used by the twin (``--plant khepera``) and by ``nmpc-khepera run``; off by default.
    Gains act on speeds in units (8 mm/s): ``kp`` is dimensionless, ``ki`` in 1/s.
    The loop runs every ``period_s`` and at least once per sample.
    """

    enabled: bool = False
    kp: float = bounded(0.5, 0.0, 100.0)
    ki: float = bounded(20.0, 0.0, 1e4, "1/s")
    period_s: float = bounded(0.01, 0.001, 0.1, "s")

    def __post_init__(self) -> None:
        check_ranges(self, "wheel_pi.")


@dataclass(frozen=True)
class Problem:
    """One closed-loop scenario.

    Parameters
    ----------
    name : str
        The problem's name (its file stem when loaded from a file).
    description : str
        One line shown by ``nmpc-khepera problems``.
    reference : Reference
        The trajectory to follow.
    x0 : tuple of 3 floats
        Initial pose (x, y, θ) in m, m, rad.
    dt : float
        Loop sample time, s.
    steps : int
        Number of samples N; the run covers t = 0 … N·dt.
    horizon, weights, limits, model : see their classes.
    u0 : tuple of 2 floats
        Input (v, ω) applied before t = 0 (thesis Table 1: zero).
    plant : PlantKind
        The plant the loop drives.
    mismatch : Mismatch
        How the plant deviates from the controllers' model.
    ideal : IdealSettings
        The ideal plant's actuator limit (``ideal.saturate``).
    twin : TwinSettings
        Physics and camera model of the ``khepera`` plant (``twin.<field>``).
    wheel_pi : WheelPiSettings
        Optional per-wheel PI speed loops in the inner loop (``wheel_pi.enabled=true``).
    controller : dict
        Controller parameters (``controller.<param>``) by name, typed
        (``{"Kp": 5.0}``), checked against the controller's ``Params``.
    solver : dict
        Solver options (``solver.<option>``) by name, passed to the solver.
    tuning : dict
        Settings for particular controllers, by registered name or family
        prefix (``"ebcuf"`` matches ``ebcuf-a`` … ``ebcuf-track``): typed
        changes by dotted path, as :func:`with_settings` takes them
        (``{"ebcuf": {"controller.Kp": 5.0, "controller.kx_poles": (-2.0, -2.0)}}``),
        applied when that controller runs the problem, before the user's ``--set``.
    arena : Arena or None
        Walls around the table (:mod:`nmpc_khepera.world`), a physical contact
        for the twin and the emulator and what the proximity sensors see; None
        (the default) is an open table. ``--set arena=X_MIN,X_MAX,Y_MIN,Y_MAX``
        (m), ``arena.x_max=0.3``, ``arena=none``. The start pose's body must
        lie inside it.
    obstacles : tuple of Obstacle
        Round obstacles on the table (:class:`~nmpc_khepera.world.Obstacle`,
        m), in the arena's world: a physical contact for the twin and the
        emulator, seen by the IR sensors, drawn by the synthetic camera, and
        soft constraints of the constrained controllers (docs/design.md §3.10).
        ``--set obstacles=X,Y,R;X,Y,R`` (m), ``obstacles=none``. The start
        pose's body must be clear of each, and each must lie inside the arena.
    """

    name: str
    reference: Reference
    description: str = ""
    x0: Vector = (0.0, 0.0, 0.0)
    dt: float = bounded(0.01, MIN_SAMPLE_S, MAX_SAMPLE_S, "s")
    steps: int = bounded(1000, 1, MAX_STEPS, integer=True)
    horizon: Horizon = field(default_factory=Horizon)
    weights: Weights = field(default_factory=Weights)
    limits: Limits = field(default_factory=Limits)
    model: ModelSettings = field(default_factory=ModelSettings)
    u0: Vector = (0.0, 0.0)
    plant: PlantKind = PlantKind.IDEAL
    mismatch: Mismatch = field(default_factory=Mismatch)
    ideal: IdealSettings = field(default_factory=IdealSettings)
    twin: TwinSettings = field(default_factory=TwinSettings)
    wheel_pi: WheelPiSettings = field(default_factory=WheelPiSettings)
    controller: dict[str, ControllerValue] = field(default_factory=dict)
    solver: dict[str, SolverOption] = field(default_factory=dict)
    tuning: dict[str, Mapping[str, Any]] = field(default_factory=dict)
    arena: Arena | None = None
    obstacles: tuple[Obstacle, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.reference, Reference):
            raise ProblemError(f"reference: must be a Reference, got {type(self.reference).__name__}")
        x0 = _finite_vector("x0", self.x0, (3,), "3 numbers X,Y,TH")
        if max(abs(x0[0]), abs(x0[1])) > WORLD_M or abs(x0[2]) > HEADING_RAD:
            raise ProblemError(f"x0: x and y must be in [−{WORLD_M:g}, {WORLD_M:g}] m and θ in "
                               f"[−{HEADING_RAD:g}, {HEADING_RAD:g}] rad, got {x0}")
        object.__setattr__(self, "x0", x0)
        u0 = _finite_vector("u0", self.u0, (2,), "2 numbers V,OMEGA")
        if abs(u0[0]) > 10.0 or abs(u0[1]) > 100.0:
            raise ProblemError(f"u0: v must be in [−10, 10] m/s and ω in [−100, 100] rad/s, got {u0}")
        object.__setattr__(self, "u0", u0)
        check_ranges(self, "")
        if self.steps * self.dt > MAX_DURATION_S:
            raise ProblemError(f"steps: steps·dt must be ≤ {MAX_DURATION_S:g} s (a day), got {self.steps} "
                               f"× {self.dt:g} s")
        if self.horizon.dt is not None and self.horizon.dt < self.dt * (1 - 1e-9):
            raise ProblemError(f"horizon.dt: must be ≥ dt = {self.dt:g} s (a coarser prediction step), "
                               f"got {self.horizon.dt:g}")
        Np, Nc = self.horizon.Np, self.horizon.Nc
        if len(self.weights.Q) not in (3, 3 * Np):
            raise ProblemError(f"weights.Q: expected 3 or 3·Np = {3 * Np} numbers, got {len(self.weights.Q)}")
        if len(self.weights.Lambda) not in (2, 2 * (Nc + 1)):
            raise ProblemError(
                f"weights.Lambda: expected 2 or 2·(Nc+1) = {2 * (Nc + 1)} numbers, got {len(self.weights.Lambda)}"
            )
        object.__setattr__(self, "plant", PlantKind(self.plant))
        for who, changes in self.tuning.items():
            if not isinstance(changes, Mapping):
                raise ProblemError(f"tuning.{who}: expected a mapping of dotted keys to values "
                                   f"({{'controller.Kp': 5.0}}), got {type(changes).__name__}")
        if self.arena is not None:
            arena = coerce("arena", Arena, self.arena)  # an Arena, or 4 numbers X_MIN,X_MAX,Y_MIN,Y_MAX
            object.__setattr__(self, "arena", arena)
            if not arena.contains(x0[0], x0[1], BODY_RADIUS_M):
                raise ProblemError(f"x0: the start pose ({x0[0]:g}, {x0[1]:g}) is outside the arena "
                                   f"{arena.describe()} (the body, radius {BODY_RADIUS_M:g} m, must fit)")
        obstacles = coerce("obstacles", tuple[Obstacle, ...], self.obstacles)
        object.__setattr__(self, "obstacles", obstacles)
        for i, obstacle in enumerate(obstacles):
            if self.arena is not None and not self.arena.contains(obstacle.x, obstacle.y, obstacle.radius):
                raise ProblemError(f"obstacles[{i}]: {obstacle.describe()} is not inside the arena "
                                   f"{self.arena.describe()}")
            if obstacle.clearance(x0[0], x0[1]) < 0:
                raise ProblemError(f"x0: the start pose ({x0[0]:g}, {x0[1]:g}) is inside obstacles[{i}] "
                                   f"{obstacle.describe()} (the body, radius {BODY_RADIUS_M:g} m, must be clear)")

    @property
    def prediction_dt(self) -> float:
        """The controller's prediction step: ``horizon.dt`` or else ``dt``."""
        return self.horizon.dt if self.horizon.dt is not None else self.dt

    @property
    def duration(self) -> float:
        """Length of the run, s."""
        return self.steps * self.dt


# --------------------------------------------------------------------------
# Settings by dotted path
# --------------------------------------------------------------------------

_FIXED_SECTIONS = ("horizon", "weights", "limits", "model", "reference", "mismatch", "ideal", "twin")
#: Fields no setting changes: a problem's identity, and its per-controller tuning.
_UNSETTABLE = ("name", "description", "tuning")


def _field_hints(obj: Any) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(obj)}
    return {name: hint for name, hint in typing.get_type_hints(type(obj)).items() if name in names}


def _settable_keys(obj: Any, prefix: str) -> list[str]:
    """Dotted leaf keys of a dataclass, as settings address them."""
    keys = []
    for f in dataclasses.fields(obj):
        if f.name in _UNSETTABLE:
            continue
        value = getattr(obj, f.name)
        if f.name in OPEN_SECTIONS:
            keys.append(f"{prefix}{f.name}.<name>")
        elif dataclasses.is_dataclass(value):
            keys += _settable_keys(value, f"{prefix}{f.name}.")
            if isinstance(value, Reference):
                keys.append(f"{prefix}{f.name}.kind")
        else:
            keys.append(f"{prefix}{f.name}")
    return keys


def _apply_tree(obj: Any, tree: Mapping[str, Any], prefix: str) -> Any:
    """Replace the fields of a dataclass in one go, so cross-field checks see all changes."""
    hints = _field_hints(obj)
    changes = {}
    for name, sub in tree.items():
        key = f"{prefix}{name}"
        if name not in hints:
            valid = ", ".join(_settable_keys(obj, prefix))
            raise UnknownNameError(f"--set: unknown key {key!r}; valid: {valid}")
        current = getattr(obj, name)
        if isinstance(sub, dict):
            if not dataclasses.is_dataclass(current):
                raise UnknownNameError(f"--set: {key!r} has no sub-keys")
            changes[name] = _apply_tree(current, sub, f"{key}.")
        else:
            changes[name] = coerce(key, hints[name], sub)
    try:
        return dataclasses.replace(obj, **changes)
    except ProblemError as error:
        # Motors name their fields "motors.<side>.<field>": say whose motors (twin. or model.).
        if isinstance(obj, Motors) and str(error).startswith("motors."):
            raise ProblemError(prefix + str(error)[len("motors."):]) from None
        raise


def with_settings(problem: Problem, changes: Mapping[str, Any]) -> Problem:
    """``problem`` with typed changes by dotted path, applied in one go and re-validated.

    ``with_settings(problem, {"horizon.Np": 10, "x0": (0.06, 0.04, 0.78)})``.
    ``reference.kind`` starts a new reference of that kind (its other keys then
    apply); ``controller.<param>`` and ``solver.<option>`` add to those sections.
    Text from the command line becomes such changes in
    :func:`nmpc_khepera.settings_text.parse_assignments` (docs/design.md §4.2).

    Raises
    ------
    ProblemError
        A value of the wrong type or out of range.
    UnknownNameError
        A key that does not exist.
    """
    tree: dict[str, Any] = {}
    open_changes: dict[str, dict[str, Any]] = {section: {} for section in OPEN_SECTIONS}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if head in OPEN_SECTIONS:
            if not rest:
                raise ProblemError(f"--set: expected {head}.<name>=VALUE, got {key!r}")
            open_changes[head][rest] = value
            continue
        if head in _FIXED_SECTIONS and not rest:
            raise UnknownNameError(f"--set: {head!r} needs a sub-key, e.g. {head}.<name>; see problems --show")
        node = tree
        parts = key.split(".")
        for depth, part in enumerate(parts[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                whole = ".".join(parts[: depth + 1])
                raise ProblemError(f"--set: {key!r} conflicts with {whole!r}, also set: give the whole or its fields")
        if isinstance(node.get(parts[-1]), dict):
            raise ProblemError(f"--set: {key!r} conflicts with its fields, also set: give the whole or its fields")
        node[parts[-1]] = value
    if set(_UNSETTABLE) & set(tree):
        raise UnknownNameError("--set: 'name', 'description' and 'tuning' cannot be overridden")
    reference_tree = tree.get("reference")
    if isinstance(reference_tree, dict) and "kind" in reference_tree:
        # A new kind of reference starts from that kind's defaults; its other keys then apply.
        problem = dataclasses.replace(problem, reference=make_reference(reference_tree.pop("kind")))
        if not reference_tree:
            tree.pop("reference")
    updated = _apply_tree(problem, tree, "") if tree else problem
    extra = {section: {**getattr(updated, section), **values} for section, values in open_changes.items() if values}
    return dataclasses.replace(updated, **extra) if extra else updated


def apply_overrides(problem: Problem, assignments: Iterable[str]) -> Problem:
    """Apply ``--set KEY=VALUE`` texts (docs/design.md §4.2): :func:`with_settings` of their parsed values."""
    return with_settings(problem, parse_assignments(problem, assignments))


def describe_ranges(problem: Problem) -> dict[str, str]:
    """The valid range of every numeric key of ``problems --show``, as validation states it."""
    ranges = {"x0": f"x, y in [−{WORLD_M:g}, {WORLD_M:g}] m, θ in [−{HEADING_RAD:g}, {HEADING_RAD:g}] rad",
              "u0": "v in [−10, 10] m/s, ω in [−100, 100] rad/s",
              "arena": f"X_MIN,X_MAX,Y_MIN,Y_MAX in [−{WORLD_M:g}, {WORLD_M:g}] m, or none",
              "obstacles": f"X,Y,R;X,Y,R… with x, y in [−{WORLD_M:g}, {WORLD_M:g}] m and R in (0, {WORLD_M:g}] m, "
                           f"or none"}

    def walk(value: Any, prefix: str) -> None:
        for item in dataclasses.fields(value):
            sub = getattr(value, item.name)
            if dataclasses.is_dataclass(sub):
                walk(sub, f"{prefix}{item.name}.")
            elif "range" in item.metadata:
                ranges[f"{prefix}{item.name}"] = str(item.metadata["range"])

    walk(problem.reference, "reference.")
    walk(problem, "")
    return ranges


# --------------------------------------------------------------------------
# Finding and loading problems by name
# --------------------------------------------------------------------------

#: The repository's ``problems/`` folder, shipped as ``nmpc_khepera.builtin_problems``.
PROBLEMS = Catalog("nmpc_khepera.builtin_problems", "PROBLEM", Problem, "problem", "--problems")


def list_problems(extra_dirs: Iterable[Path] = ()) -> list[Problem]:
    """All problems found, sorted by name."""
    return PROBLEMS.load_all(extra_dirs)


def load_problem(name: str, extra_dirs: Iterable[Path] = ()) -> Problem:
    """Load a problem by name (file stem) or by the path of a ``.py`` file."""
    return PROBLEMS.load(name, extra_dirs)
