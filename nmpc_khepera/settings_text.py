"""Settings as text, at the command line's edge: ``--set KEY=VALUE`` in, ``problems --show`` out.

This is the only module that reads ``KEY=VALUE`` text and turns text into
typed values (docs/design.md §4.2). Inside the package settings are typed:
:func:`nmpc_khepera.problem.with_settings` takes ``{"horizon.Np": 10, "x0":
(0.06, 0.04, 0.78)}``. Here :func:`parse_assignments` turns ``["horizon.Np=10",
"x0=0.06,0.04,0.78"]`` into that mapping, using the type hints of the
problem's fields and the one conversion function :func:`coerce`; controllers
use :func:`coerce` too, for their ``controller.<param>`` values. Text is built
again only for people: :func:`describe` (``problems --show``) and
:func:`render` (the ``overrides`` column of a sweep's ``results.csv``).

The module knows dataclasses, not the Problem: it imports nothing of
:mod:`nmpc_khepera.problem`, which imports it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import re
import types
import typing
from typing import Any, Iterable, Mapping

from .errors import ProblemError
from .model import Motors
from .references import Points, make_reference, read_points
from .world import Arena, Obstacle

Vector = tuple[float, ...]

#: Free-form sections: their keys are checked by their consumer (the controller, the solver).
OPEN_SECTIONS = ("controller", "solver")


def parse_value(text: str) -> float | int | Vector | str:
    """A number, a comma-separated vector of numbers, or else the string itself (an open section's value)."""
    text = text.strip()
    if "," in text:
        parts = [p.strip() for p in text.split(",")]
        try:
            return tuple(float(p) for p in parts)
        except ValueError:
            return text
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


def parse_vector(text: str, name: str, length: int) -> Vector:
    """Parse ``length`` comma-separated numbers (negative values allowed), as for ``--x0``."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vector = tuple(float(p) for p in parts)
    except ValueError:
        raise ProblemError(f"{name}: expected {length} comma-separated numbers, got {text!r}") from None
    if len(vector) != length:
        raise ProblemError(f"{name}: expected {length} comma-separated numbers, got {len(vector)} in {text!r}")
    return vector


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def coerce(key: str, hint: Any, value: Any) -> Any:
    """``value`` as the type ``hint`` of setting ``key``: the one conversion of settings.

    Parameters
    ----------
    key : str
        The dotted key, named in errors (``horizon.Np``, ``controller.Kp``).
    hint : type
        The field's type hint: bool, int, float, str, an enum, a tuple of
        floats, :class:`~nmpc_khepera.model.Motors`, an
        :class:`~nmpc_khepera.world.Arena` (4 numbers), or one of these or None.
    value : object
        A typed value (checked and widened: 5 → 5.0 for a float, −2 → (−2.0,)
        for a tuple), or the text of a ``--set`` (parsed).

    Raises
    ------
    ProblemError
        A value that is not of the type, naming ``key`` and what it expects.
    """
    text = value.strip() if isinstance(value, str) else None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        if value is None or (text is not None and text.lower() in ("none", "null", "")):
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return coerce(key, inner, value)
    if hint is bool:
        lowered = str(value).strip().lower()  # also 1 and 0, as an open section's value parses
        if isinstance(value, bool):
            return value
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ProblemError(f"{key}: expected true or false, got {value!r}")
    if hint in (int, float):
        what = "an integer" if hint is int else "a number"
        if text is not None:
            with contextlib.suppress(ValueError):
                return hint(text)
        elif _is_number(value) and (hint is float or isinstance(value, int)):
            return hint(value)  # an int widens to a float; a float is no integer
        raise ProblemError(f"{key}: expected {what}, got {value!r}")
    if origin is tuple and args and args[0] is Obstacle:
        return _obstacles(key, value)
    if hint == Points:
        return _points(key, value)
    if origin is tuple:
        values = parse_value(text) if text is not None else value
        values = values if isinstance(values, (tuple, list)) else (values,)
        if not all(_is_number(v) for v in values):
            raise ProblemError(f"{key}: expected a number or comma-separated numbers, got {value!r}")
        return tuple(float(v) for v in values)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        if isinstance(value, hint):
            return value
        try:
            return hint(text if text is not None else value)
        except ValueError:
            raise ProblemError(f"{key}: unknown value {value!r}; valid: {', '.join(m.value for m in hint)}") from None
    if hint is Motors:
        return value if isinstance(value, Motors) else Motors.load(value)  # a parameter file
    if hint is Arena:
        if isinstance(value, Arena):
            return value
        walls = parse_value(text) if text is not None else value
        if not (isinstance(walls, (tuple, list)) and len(walls) == 4 and all(_is_number(v) for v in walls)):
            raise ProblemError(f"{key}: expected 4 comma-separated numbers X_MIN,X_MAX,Y_MIN,Y_MAX in m "
                               f"(or none), got {value!r}")
        return Arena(*(float(v) for v in walls))
    if hint is str and text is not None:
        return value
    if text is not None:
        raise ProblemError(f"{key}: cannot be set from the command line")
    return value


def _obstacles(key: str, value: Any) -> tuple[Obstacle, ...]:
    """Obstacles from ``X,Y,R;X,Y,R`` text (``none`` or empty: none) or from typed values (Obstacle or 3 numbers)."""
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in ("", "none", "null"):
            return ()
        # ';' on the command line; '|' in the overrides column of results.csv, whose pairs ';' separates.
        items: list[Any] = [parse_value(part) for part in re.split(r"[;|]", text) if part.strip()]
    elif isinstance(value, Obstacle):
        items = [value]
    else:
        items = list(value)
    obstacles = []
    for i, item in enumerate(items):
        if isinstance(item, Obstacle):
            obstacles.append(item)
            continue
        if not (isinstance(item, (tuple, list)) and len(item) == 3 and all(_is_number(v) for v in item)):
            raise ProblemError(f"{key}[{i}]: expected 3 comma-separated numbers X,Y,R in m "
                               f"(obstacles separated by ';'), got {item!r}")
        obstacles.append(Obstacle(*(float(v) for v in item)))
    return tuple(obstacles)


def _points(key: str, value: Any) -> Any:
    """Waypoints from ``X,Y;X,Y`` text or ``@FILE`` (a CSV file of x,y rows); typed pairs pass to the reference."""
    if not isinstance(value, str):
        return value  # the reference checks typed pairs
    text = value.strip()
    if text.startswith("@"):
        return read_points(text[1:].strip())
    points = []
    # ';' on the command line; '|' in the overrides column of results.csv, as for obstacles.
    for i, part in enumerate(p for p in re.split(r"[;|]", text) if p.strip()):
        item = parse_value(part)
        if not (isinstance(item, tuple) and len(item) == 2):
            raise ProblemError(f"{key}[{i}]: expected 2 comma-separated numbers X,Y in m (points separated by ';', "
                               f"or @FILE for a CSV file), got {part.strip()!r}")
        points.append(item)
    return tuple(points)


def _hint(root: Any, key: str, reference: Any) -> Any:
    """The type hint of dotted ``key`` in the dataclass tree ``root`` (``reference`` as it will be); None if none."""
    parts = key.split(".")
    node = root
    for depth, part in enumerate(parts):
        if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
            return None
        if depth == len(parts) - 1:
            return typing.get_type_hints(type(node))[part]
        node = reference if depth == 0 and part == "reference" else getattr(node, part)
    return None


def parse_assignments(root: Any, assignments: Iterable[str]) -> dict[str, Any]:
    """``KEY=VALUE`` texts as typed dotted-path changes of the dataclass ``root`` (a Problem).

    A value is converted by :func:`coerce` to the type of its field (a path to
    a parameter file for a ``motors`` key); an open section's value
    (``controller.<param>``, ``solver.<option>``) is a number, a vector or a
    string, for its consumer to check. A key that names no field keeps its
    text (so does a whole section, ``weights=1``): :func:`nmpc_khepera.problem.with_settings`
    rejects it, listing the valid keys.

    Raises
    ------
    ProblemError
        A malformed assignment or value.
    """
    pairs = []
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ProblemError(f"--set: expected KEY=VALUE, got {assignment!r}")
        head, _, rest = key.partition(".")
        if head in OPEN_SECTIONS and not rest:
            raise ProblemError(f"--set: expected {head}.<name>=VALUE, got {assignment!r}")
        pairs.append((key, text))
    kinds = [text.strip() for key, text in pairs if key == "reference.kind"]
    # A new kind of reference starts from that kind's defaults: its keys are that kind's.
    reference = make_reference(kinds[-1]) if kinds else getattr(root, "reference", None)
    changes: dict[str, Any] = {}
    for key, text in pairs:
        head = key.partition(".")[0]
        if head in OPEN_SECTIONS:
            changes[key] = parse_value(text)
        elif key == "reference.kind":
            changes[key] = text.strip()
        else:
            hint = _hint(root, key, reference)
            # A section as a whole (``weights=1``) keeps its text too: with_settings asks for a sub-key.
            section = isinstance(hint, type) and not issubclass(hint, (bool, int, float, str, enum.Enum, Motors))
            changes[key] = text if hint is None or section else coerce(key, hint, text)
    return changes


def format_value(value: Any) -> str:
    """A setting's value as people read it: ``0.06,0.04`` for a vector, an enum's value, ``none``."""
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, Arena):
        value = (value.x_min, value.x_max, value.y_min, value.y_max)
    if isinstance(value, tuple) and value and all(isinstance(v, Obstacle) for v in value):
        return ";".join(f"{o.x:g},{o.y:g},{o.radius:g}" for o in value)
    if isinstance(value, tuple) and value and all(isinstance(v, tuple) for v in value):
        return ";".join(format_value(v) for v in value)  # waypoints
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return "none" if value is None else str(value)


def render(changes: Mapping[str, Any]) -> str:
    """Typed changes as ``KEY=VALUE;…`` in full precision, for the ``overrides`` column of ``results.csv``."""

    def exact(value: Any) -> str:
        if isinstance(value, Arena):
            value = (value.x_min, value.x_max, value.y_min, value.y_max)
        if isinstance(value, Obstacle):
            value = (value.x, value.y, value.radius)
        if isinstance(value, tuple) and value and all(isinstance(v, Obstacle) for v in value):
            return "|".join(exact(v) for v in value)
        if isinstance(value, tuple) and value and all(isinstance(v, tuple) for v in value):
            return "|".join(exact(v) for v in value)  # waypoints
        if isinstance(value, tuple):
            return ",".join(exact(v) for v in value)
        if isinstance(value, float):
            return repr(value)
        if isinstance(value, bool):
            return str(value).lower()
        return format_value(value)

    return ";".join(f"{key}={exact(value)}" for key, value in changes.items())


def _describe_dataclass(value: Any, prefix: str) -> list[tuple[str, str]]:
    rows = []
    for sub in dataclasses.fields(value):
        item = getattr(value, sub.name)
        if dataclasses.is_dataclass(item):
            rows += _describe_dataclass(item, f"{prefix}{sub.name}.")
        else:
            rows.append((f"{prefix}{sub.name}", format_value(item)))
    return rows


def describe(problem: Any) -> list[tuple[str, str]]:
    """Every settable key of the problem with its current value, for ``problems --show``."""
    rows = [("reference.kind", problem.reference.kind)]
    rows += [(f"reference.{k}", format_value(v)) for k, v in problem.reference.params().items()]
    for f in dataclasses.fields(problem):
        value = getattr(problem, f.name)
        if f.name in ("name", "description", "reference", "tuning"):
            continue
        if dataclasses.is_dataclass(value):
            rows += _describe_dataclass(value, f"{f.name}.")
        elif isinstance(value, Mapping):
            rows += [(f"{f.name}.{k}", format_value(v)) for k, v in value.items()]
        else:
            rows.append((f.name, format_value(value)))
    return rows


def show_lines(problem: Any, ranges: Mapping[str, str], params: Any = None) -> list[str]:
    """The lines of ``problems --show``: every key, its value and its valid range (``params``: a controller's)."""
    lines = [f"# {problem.name}: {problem.description}"]
    for key, value in describe(problem):
        lines.append(f"{key} = {value}" + (f"  # {ranges[key]}" if key in ranges else ""))
    for f in dataclasses.fields(params) if params is not None else ():
        valid = f.metadata.get("range")
        value = getattr(params, f.name)
        lines.append(f"controller.{f.name} = {getattr(value, 'value', value)}" + (f"  # {valid}" if valid else ""))
    lines.append("# solver.<option> = VALUE passes an option to the controller's solver")
    return lines
