"""The ``nmpc-khepera`` command line (docs/design.md §5).

Every user error (unknown name, malformed value, impossible setting) ends in
one line on stderr naming what was wrong and the valid choices, exit code 2,
no traceback and no output directory.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

# Ctrl-C while the numeric libraries are still importing: leave quietly. Only for the imports: the
# previous handler is back once they are done, so importing this module leaves a script's Ctrl-C alone.
_SIGINT_BEFORE_IMPORTS = signal.signal(signal.SIGINT, lambda *_: sys.exit(130))

import argparse
import dataclasses
import json
import logging
import time
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import __version__, jsonio
from .bounds import Range
from .controllers import CONTROLLERS, checked_controller, configure, lookup, make_controller
from .errors import NmpcKheperaError, ProblemError
from .interrupts import interrupt_checkpoints, is_interrupt
from .loop import run
from .output import atomic_directory, check_output, check_output_file, markdown_table, run_metrics, write_run
from .plotting import plot_all
from .problem import MAX_HORIZON, PlantKind, Problem, apply_overrides, describe_ranges, list_problems, load_problem
from .settings_text import parse_assignments, parse_vector, show_lines

signal.signal(signal.SIGINT, _SIGINT_BEFORE_IMPORTS)

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
PROG = "nmpc-khepera"
_VECTOR_OPTIONS = ("--x0",)  # their values may start with '-', e.g. --x0 -0.04,0.06,3.93


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(EXIT_USAGE, f"{PROG}: error: {message} (see {self.prog} --help)\n")


def _in_range(valid: Range):
    """An argparse ``type`` that reads a number and refuses it outside ``valid`` with one line naming the range."""

    def convert(text: str):
        try:
            value = int(text) if valid.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number {valid}, got {text!r}") from None
        if not valid.contains(value):
            raise argparse.ArgumentTypeError(f"must be {valid}, got {text}")
        return value

    return convert


#: Seeds of numpy's generators are unsigned 32-bit integers here.
_SEED = Range(0, 2**32 - 1, integer=True)


def _join_vector_options(argv: Sequence[str]) -> list[str]:
    """Turn ``--x0 -0.04,…`` into ``--x0=-0.04,…`` so argparse does not read it as an option."""
    joined: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        if token in _VECTOR_OPTIONS:
            value = next(tokens, None)
            joined.append(token if value is None else f"{token}={value}")
        else:
            joined.append(token)
    return joined


def _add_problem_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("problem", metavar="PROBLEM", help="problem name (see 'problems') or path to a .py file")
    parser.add_argument("--plant", choices=[k.value for k in PlantKind], default=None, help="plant to drive")
    parser.add_argument("--x0", metavar="X,Y,TH", help="initial pose in m, m, rad (negative values allowed)")
    parser.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
        help="override a problem field by dotted path, e.g. horizon.Np=10 (repeatable; see problems --show)",
    )  # fmt: skip
    parser.add_argument("--seed", type=_in_range(_SEED), default=0, help="seed of everything random (default 0)")
    parser.add_argument("--out", metavar="DIR", type=Path, help="output directory")
    _add_problem_dirs(parser)
    parser.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="log warnings and details to stderr")


def _add_problem_dirs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--problems", dest="problem_dirs", metavar="DIR", type=Path, action="append", default=[],
                        help="extra folder of problem files (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = _Parser(prog=PROG, description="Estimation and predictive control of a Khepera robot.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log warnings and details to stderr")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    listing = commands.add_parser("problems", help="list problems, or show one problem's settings")
    listing.add_argument("--show", metavar="NAME", help="print every settable key of NAME with its value")
    listing.add_argument("--controller", metavar="NAME",
                         help="with --show: the problem as NAME runs it, and NAME's controller.<param> keys")
    _add_problem_dirs(listing)

    simulate = commands.add_parser("simulate", help="simulate one controller on a problem")
    _add_problem_options(simulate)
    simulate.add_argument("--controller", required=True, metavar="NAME", help=f"one of: {', '.join(CONTROLLERS)}")
    simulate.add_argument("--json", action="store_true", help="print the metrics as one JSON object on stdout")

    compare = commands.add_parser("compare", help="overlay several controllers on one problem")
    _add_problem_options(compare)
    compare.add_argument("--controllers", required=True, metavar="A,B,...", help=f"from: {', '.join(CONTROLLERS)}")

    sweep = commands.add_parser("sweep", help="run an experiment's grid of runs in parallel processes or on Dask")
    from .sweep import EXPERIMENTS

    sweep.add_argument("experiment", metavar="EXPERIMENT",
                       help=f"experiment name ({', '.join(EXPERIMENTS.files())}) or path to a .py file")
    sweep.add_argument("--workers", type=_in_range(Range(1, 256, integer=True)), default=1,
                       help="worker processes of the local pool or of --dask local (default 1)")
    sweep.add_argument("--dask", metavar="ADDRESS|local",
                       help="run on the Dask scheduler at ADDRESS (tcp://HOST:PORT), or 'local' for a loopback "
                            "LocalCluster; needs the 'cluster' extra")
    sweep.add_argument("--report", action="store_true",
                       help="also write the comparison report (report.md with tables and figures)")
    sweep.add_argument("--out", metavar="DIR", type=Path, help="output directory (default out/sweep-EXPERIMENT)")
    sweep.add_argument("--experiments", dest="experiment_dirs", metavar="DIR", type=Path, action="append",
                       default=[], help="extra folder of experiment files (repeatable)")
    _add_problem_dirs(sweep)

    codegen = commands.add_parser("codegen", help="generate and compile C solvers (nmpc-rti, nmpc-dyn, nmpc, lmpc-qp)")
    _add_problem_options(codegen)
    codegen.add_argument("--controller", required=True, metavar="NAME", help="nmpc-rti, nmpc-dyn, nmpc or lmpc-qp")

    bench = commands.add_parser("bench", help="time IPOPT, fatrop, the RTIs, the linear MPCs and the EKF side by side")
    bench.add_argument("--horizons", default="10,20,50,100", metavar="N,N,...",
                       help="horizons Np (default 10,20,50,100)")
    bench.add_argument("--steps", type=_in_range(Range(30, 100_000, integer=True)), default=300,
                       help="closed-loop steps per solver, 30 … 100000 (default 300; 20 warm-up steps are dropped)")
    bench.add_argument("--no-c-main", action="store_true", help="skip building and running the C main")
    bench.add_argument("--no-compile", action="store_true",
                       help="skip every compiled row (C libraries and C mains): no C compiler needed")

    vision = commands.add_parser("vision-demo",
                                 help="run every detector on rendered frames; annotated PNGs and a table")
    vision.add_argument("--out", metavar="DIR", type=Path, default=Path("out") / "vision", help="default out/vision")
    vision.add_argument("--poses", type=_in_range(Range(1, 10_000, integer=True)), default=12,
                        help="poses per detector (default 12)")
    vision.add_argument("--seed", type=_in_range(_SEED), default=0)
    vision.add_argument("--resolution", default="640x480", metavar="WxH", help="default 640x480")
    vision.add_argument("--noise", type=_in_range(Range(0, 100, "grey levels")), default=5.0,
                        help="pixel noise σ, grey levels (default 5)")

    calibrate = commands.add_parser("calibrate", help="pixel-to-floor calibration from marked points in an image")
    calibrate.add_argument("--image", type=Path, required=True, help="image of the floor with the marked points")
    calibrate.add_argument("--points", type=Path, required=True,
                           help='JSON: {"pixels": [[u, v], ...], "world": [[x, y], ...] (m), optional '
                                '"camera_matrix", "distortion", "camera_position", "plate_height"}')
    calibrate.add_argument("--out", type=Path, required=True, metavar="FILE", help="calibration JSON to write")

    runner = commands.add_parser("run", help="the real-time loop on a Khepera (serial port) or the emulator")
    _add_problem_options(runner)
    runner.add_argument("--controller", metavar="NAME", help=f"one of: {', '.join(CONTROLLERS)} (not with --excite)")
    runner.add_argument("--excite", choices=["steps", "chirp"],
                        help="open-loop motor excitation instead of a controller (spins in place); writes "
                             "excitation.csv for nmpc-khepera identify")
    runner.add_argument("--excite-seconds", type=float, default=20.0, metavar="S",
                        help="length of the excitation (chirp; steps take at least 19.4 s), default 20")
    target = runner.add_mutually_exclusive_group(required=True)
    target.add_argument("--port", metavar="DEVICE", help="serial device of the robot, e.g. /dev/ttyUSB0")
    target.add_argument("--emulate", action="store_true", help="drive the emulated Khepera on a pseudo-terminal")
    runner.add_argument("--camera", default="synthetic", metavar="synthetic|INDEX|VIDEO_FILE",
                        help="camera source (synthetic needs --emulate); default synthetic")
    runner.add_argument("--calibration", type=Path, help="calibration JSON for a real camera")
    runner.add_argument("--detector", default="thesis", choices=["thesis", "blobs", "aruco"],
                        help="pose detector on the frames (default thesis: the fastest, ~0.5–1 ms a frame)")
    runner.add_argument("--fps", type=float, default=None,
                        help="frame rate of the synthetic camera, frames/s in [1, 1000] (default 2/Ts, at most 200)")
    runner.add_argument("--ts", type=float, help="sample time, s (default: the problem's dt; 0.01 with --excite)")
    runner.add_argument("--baud", type=int, default=115200,
                        help="serial baud rate: the Khepera II's mode switch selects 9600, 19200, 38400, 57600 "
                             "or 115200 (default 115200); the emulator models the wire time at it")
    runner.add_argument("--dithering", action="store_true", help="two-rate commands within each sample")

    identify = commands.add_parser("identify", help="fit each wheel's motor (gain, lag, dead zone, break-away) "
                                                    "to an excitation log")
    identify.add_argument("log", metavar="LOG.csv", type=Path, help="a log of run --excite")
    identify.add_argument("--out", metavar="DIR", type=Path,
                          help="output directory for motors.json, fit.png, fit.md (default out/identify-LOG)")

    emulate = commands.add_parser("emulate", help="serve an emulated Khepera on a pseudo-terminal until Ctrl-C")
    from .bounds import declared_range
    from .hardware.emulator import BAUDRATES, Faults

    lifetime = Range(0, 604800, "s", low_open=True)  # up to a week
    garble, drop, delay = (declared_range(Faults, name) for name in ("garble_rate", "drop_rate", "extra_delay_s"))
    emulate.add_argument("--seconds", type=_in_range(lifetime), default=None,
                         help=f"stop after this long, {lifetime} (default: never)")
    emulate.add_argument("--garble", type=_in_range(garble), default=0.0,
                         help=f"probability of a garbled reply, {garble}")
    emulate.add_argument("--drop", type=_in_range(drop), default=0.0, help=f"probability of a dropped reply, {drop}")
    emulate.add_argument("--delay", type=_in_range(delay), default=0.0, help=f"extra delay per reply, {delay}")
    emulate.add_argument("--baud", type=int, choices=BAUDRATES, default=115200,
                         help="the serial rate whose wire time is modelled, 8N2 (default 115200)")

    demo = commands.add_parser("demo", help="the main job: every controller on the thesis scenarios")
    demo.add_argument("--out", metavar="DIR", type=Path, default=Path("out"), help="output directory (default out)")
    return parser


def _build_problem(args: argparse.Namespace, controller: str, extra: Mapping[str, Any] | None = None) -> Problem:
    """The problem as ``controller`` runs it: its defaults, then --set, typed ``extra`` changes, --x0 and --plant."""
    problem = load_problem(args.problem, args.problem_dirs)
    problem = configure(problem, controller, {**parse_assignments(problem, args.overrides), **(extra or {})})
    if args.x0 is not None:
        problem = dataclasses.replace(problem, x0=parse_vector(args.x0, "--x0", 3))
    if args.plant is not None:
        problem = dataclasses.replace(problem, plant=PlantKind(args.plant))
    return problem


def _controller_names(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",")]
    if not all(names):
        raise ProblemError(f"--controllers: expected a comma-separated list from: {', '.join(CONTROLLERS)}, "
                           f"got {text!r}")
    for name in names:
        lookup(name)  # raises with the valid names
        if names.count(name) > 1:
            raise ProblemError(f"--controllers: {name!r} is listed twice")
    return names


def _simulate_one(problem: Problem, name: str, seed: int) -> tuple:
    from .sweep import ProgressBar

    started = time.perf_counter()
    # A bar on a terminal, and in logs only for long runs; about a hundred updates per run.
    show = sys.stderr.isatty() or problem.steps >= 20000
    bar = ProgressBar(problem.steps, f"{problem.name} / {name}") if show else None
    stride = max(problem.steps // 100, 1)
    progress = (lambda k, n: bar.update(k) if k % stride == 0 or k == n else None) if bar else None
    trajectory, _ = run(problem, name, seed, progress)
    metrics = run_metrics(problem, name, trajectory)
    print(f"{problem.name} / {name}: {problem.steps} steps in {time.perf_counter() - started:.2f} s", file=sys.stderr)
    return trajectory, metrics


def _cmd_problems(args: argparse.Namespace) -> int:
    if args.show:
        problem = load_problem(args.show, args.problem_dirs)
        params = None
        if args.controller:
            problem = configure(problem, args.controller)
            params = make_controller(args.controller, problem.controller).params
        print("\n".join(show_lines(problem, describe_ranges(problem), params)))
        return 0
    problems = list_problems(args.problem_dirs)
    width = max(len(p.name) for p in problems)
    for problem in problems:
        print(f"{problem.name:<{width}}  {problem.description}")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    problem = _build_problem(args, args.controller)
    checked_controller(problem, args.controller)  # every check before anything is written
    out = args.out or Path("out") / f"{problem.name}-{args.controller}"
    check_output(out)
    trajectory, metrics = _simulate_one(problem, args.controller, args.seed)
    metrics["seed"] = args.seed
    with atomic_directory(out) as scratch:
        write_run(scratch, trajectory, metrics, f"{problem.name}: {args.controller}", problem.arena, problem.obstacles)
    if args.json:
        print(jsonio.dumps(metrics))
    else:
        print(markdown_table([(f"{problem.name} / {args.controller}", metrics)]), end="")
        print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    names = _controller_names(args.controllers)
    problems = {name: _build_problem(args, name) for name in names}
    for name, problem in problems.items():
        checked_controller(problem, name)
    problem = problems[names[0]]
    out = args.out or Path("out") / f"{problem.name}-compare"
    check_output(out)
    results = [(name, *_simulate_one(problems[name], name, args.seed)) for name in names]
    table = markdown_table([(name, metrics) for name, _, metrics in results])
    with atomic_directory(out) as scratch:
        for name, trajectory, metrics in results:
            trajectory.write_csv(scratch / f"trajectory-{name}.csv")
            jsonio.write(scratch / f"metrics-{name}.json", metrics)
        plot_all([(name, trajectory) for name, trajectory, _ in results], scratch, f"{problem.name}: comparison",
                 wheel_limit=problem.limits.wheel_speed, arena=problem.arena, obstacles=problem.obstacles)
        (scratch / "comparison.md").write_text(f"# {problem.name}: {problem.description}\n\n{table}")
    print(table, end="")
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .sweep import EXPERIMENTS, sweep

    experiment = EXPERIMENTS.load(args.experiment, args.experiment_dirs)
    out = args.out or Path("out") / f"sweep-{experiment.name}"
    check_output(out)
    sweep(experiment, out, args.workers, args.problem_dirs, dask=args.dask, report=args.report)
    if args.report:
        print(f"report: {out / 'report.md'}")
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_codegen(args: argparse.Namespace) -> int:
    from . import codegen
    from .interfaces import Exporting

    exporting = [name for name, spec in CONTROLLERS.items() if issubclass(spec.cls, Exporting)]
    if args.controller not in exporting:
        raise ProblemError(f"--controller: codegen supports {', '.join(exporting)}, got {args.controller!r}")
    problem = _build_problem(args, args.controller)
    controller = make_controller(args.controller, problem.controller)
    codegen.find_compiler()
    out = args.out or Path("out") / f"codegen-{problem.name}-{args.controller}"
    check_output(out)
    with atomic_directory(out) as scratch:
        files = codegen.write_package(typing.cast(Exporting, controller).export(problem), scratch)
    for path in files:
        print(out / path.relative_to(scratch))
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench, table

    expected = f"--horizons: expected comma-separated integers in [1, {MAX_HORIZON}], got {args.horizons!r}"
    try:
        horizons = [int(n) for n in args.horizons.split(",")]
    except ValueError:
        raise ProblemError(expected) from None
    if not horizons or min(horizons) < 1 or max(horizons) > MAX_HORIZON:
        raise ProblemError(expected)
    rows = run_bench(horizons, args.steps, c_main=not args.no_c_main, compiled=not args.no_compile,
                     progress=lambda line: print(line, file=sys.stderr))
    print(table(rows))
    return 0


def _cmd_vision_demo(args: argparse.Namespace) -> int:
    from .estimation.vision_demo import run_vision_demo

    try:
        width, height = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        raise ProblemError(f"--resolution: expected WxH such as 640x480, got {args.resolution!r}") from None
    if not (64 <= width <= 8192 and 64 <= height <= 8192):
        raise ProblemError(f"--resolution: width and height must be in 64 … 8192, got {args.resolution}")
    check_output(args.out)
    with atomic_directory(args.out) as scratch:
        table = run_vision_demo(scratch, args.poses, args.seed, width, height, args.noise)
    print(table, end="")
    print(f"wrote {args.out}/", file=sys.stderr)
    return 0


def _read_points(path: Path) -> dict:
    """The ``--points`` file: an object with ``pixels`` and ``world`` lists, and optional camera fields."""
    try:
        points = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ProblemError(f"--points: cannot read {path} as JSON: {exc}") from None
    fields = {"pixels", "world", "camera_matrix", "distortion", "camera_position", "plate_height"}
    if not isinstance(points, dict) or not {"pixels", "world"} <= set(points):
        raise ProblemError(f'--points: {path}: expected a JSON object {{"pixels": [[u, v], ...], '
                           f'"world": [[x, y], ...]}} (world in m)')
    unknown = sorted(set(points) - fields)
    if unknown:
        raise ProblemError(f"--points: {path}: unknown field {unknown[0]!r}; valid: {', '.join(sorted(fields))}")
    height = points.get("plate_height", 0.030)
    if not isinstance(height, (int, float)) or isinstance(height, bool):
        raise ProblemError(f"--points: {path}: plate_height: expected a number of m, got {height!r}")
    return points


def _is_calibration_file(path: Path) -> bool:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "homography" in data


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import cv2

    from .estimation.calibration import Calibration, refine_marks

    check_output_file(args.out, "--out", _is_calibration_file)
    image = cv2.imread(str(args.image), cv2.IMREAD_GRAYSCALE) if args.image.is_file() else None
    if image is None:
        raise ProblemError(f"--image: cannot read {args.image} as an image")
    points = _read_points(args.points)
    try:
        refined = refine_marks(image, points["pixels"])
        calibration = Calibration.from_points(refined, points["world"], points.get("camera_matrix"),
                                              points.get("distortion"), points.get("camera_position"),
                                              float(points.get("plate_height", 0.030)))
    except ProblemError as exc:
        raise ProblemError(f"--points: {args.points}: {str(exc).removeprefix('calibration: ')}") from None
    residual = calibration.to_floor(refined) - np.asarray(points["world"], dtype=float)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    calibration.save(args.out)
    rms = np.sqrt(np.mean(np.sum(residual**2, 1)))
    print(f"calibration from {len(refined)} points: RMS residual {rms * 1e3:.3f} mm"
          f", max {np.max(np.hypot(*residual.T)) * 1e3:.3f} mm; wrote {args.out}")
    return 0


@contextlib.contextmanager
def _robot_link(args: argparse.Namespace, problem: Problem, x0=None, camera=None, fps: float = 100.0):
    """``(link, emulator)``: the serial link to the robot or to an emulated one.

    ``--port`` gives the robot; ``--emulate`` an emulated one in its own
    process, placed at ``x0`` (the emulator is None otherwise), with the wire
    time of ``--baud``, and an overhead synthetic ``camera`` (a ``CameraModel``)
    rendering at ``fps`` in that process. Both are closed on the way out.
    """
    from .hardware.emulator import BAUDRATES
    from .hardware.emulator_process import EmulatorProcess
    from .hardware.link import SerialLink

    if args.baud not in BAUDRATES:
        raise ProblemError(f"--baud: must be one of {', '.join(map(str, BAUDRATES))} (the robot's mode switch), "
                           f"got {args.baud}")
    emulator = EmulatorProcess(problem.twin, problem.model.axle_length, x0 if x0 is not None else (0.0, 0.0, 0.0),
                               seed=args.seed, baudrate=args.baud, arena=problem.arena, wheel_pi=problem.wheel_pi,
                               camera=camera, fps=fps, obstacles=problem.obstacles) if args.emulate else None
    try:
        if emulator is not None:
            emulator.start()
        link = SerialLink(emulator.port if emulator else args.port, args.baud)
        if emulator is not None:  # only now: every user error before it is one line
            print(f"emulated Khepera on {emulator.port}", file=sys.stderr)
        try:
            yield link, emulator
        finally:
            link.close()
    finally:
        if emulator is not None:
            emulator.close()


def _cmd_excite(args: argparse.Namespace) -> int:
    from .hardware.excitation import excite_link, make_schedule
    from .hardware.link import LinkError

    if args.controller is not None:
        raise ProblemError("--excite: drives the motors open loop; leave out --controller")
    if args.dithering or args.x0 is not None or args.camera != "synthetic":
        raise ProblemError("--excite: drives the motors open loop with integer commands and no camera; leave out "
                           "--dithering, --x0 and --camera")
    problem = apply_overrides(load_problem(args.problem, args.problem_dirs), args.overrides)
    if not 1.0 <= args.excite_seconds <= 600.0:
        raise ProblemError(f"--excite-seconds: must be in [1, 600] s, got {args.excite_seconds}")
    schedule = make_schedule(args.excite, args.ts if args.ts is not None else 0.01, args.excite_seconds)
    out = args.out or Path("out") / f"excite-{args.excite}"
    check_output(out)
    with _robot_link(args, problem) as (link, _):
        try:
            print(f"excitation {args.excite}: {schedule.duration_s:.1f} s, spinning in place", file=sys.stderr)
            log = excite_link(link, schedule)
        except LinkError as exc:
            state = "the robot was stopped" if link.stop() else "the robot's state is unknown (it may still be driving)"
            print(f"{PROG}: error: {exc}; the excitation stopped; {state}", file=sys.stderr)
            return 1
    with atomic_directory(out) as scratch:
        log.write_csv(scratch / "excitation.csv")
    print(f"identify with: nmpc-khepera identify {out / 'excitation.csv'}")
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from .hardware.excitation import ExcitationLog
    from .identification import identify, plot_fit

    log = ExcitationLog.read_csv(args.log)
    # Logs of run --excite are all called excitation.csv: name the result after their folder.
    name = args.log.parent.name if args.log.stem == "excitation" and args.log.parent.name else args.log.stem
    out = args.out or Path("out") / f"identify-{name}"
    check_output(out)
    result = identify(log)
    with atomic_directory(out) as scratch:
        result.motors.save(scratch / "motors.json")
        plot_fit(log, result, scratch / "fit.png")
        (scratch / "fit.md").write_text(f"# Motors identified from {args.log}\n\nLog: {log.timing()}.\n\n"
                                        "95 % intervals in brackets.\n\n" + result.table())
    print(f"log: {log.timing()}")
    print(result.table())
    print(f"load with: --set twin.motors={out / 'motors.json'} (the twin) or --set model.motors=... (nmpc-dyn)")
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .estimation.calibration import Calibration
    from .estimation.camera import camera_for
    from .estimation.detectors import make_detector
    from .estimation.frames import CaptureFrames
    from .hardware.realtime import run_realtime, run_summary
    from .interfaces import FrameSource
    from .sensing import DetectedFrames, Sensing, camera_sensing, default_fps

    if args.excite is not None:
        return _cmd_excite(args)
    if args.controller is None:
        raise ProblemError("--controller: required (or --excite steps|chirp for a motor excitation)")
    problem = _build_problem(args, args.controller, {"dt": args.ts} if args.ts is not None else None)
    controller = checked_controller(problem, args.controller)
    if args.camera == "synthetic" and not args.emulate:
        raise ProblemError("--camera synthetic renders the emulated robot: use it with --emulate, or give a "
                           "camera index or video file with --calibration")
    if args.camera != "synthetic" and args.calibration is None:
        raise ProblemError("--calibration: a real camera needs a calibration file (nmpc-khepera calibrate)")
    if args.fps is not None and not 1.0 <= args.fps <= 1000.0:
        raise ProblemError(f"--fps: must be in [1, 1000] frames/s, got {args.fps}")
    out = args.out or Path("out") / f"run-{problem.name}-{args.controller}"
    check_output(out)
    calibration = None if args.camera == "synthetic" else Calibration.load(args.calibration)
    # The synthetic camera is placed to see the problem and renders the emulated robot in the emulator's process.
    model = camera_for(problem) if calibration is None else None
    with contextlib.ExitStack() as stack:
        link, emulator = stack.enter_context(_robot_link(args, problem, problem.x0, model,
                                                         args.fps or default_fps(problem.dt)))
        device: FrameSource
        if model is not None:
            assert emulator is not None, "synthetic frames render the emulated robot"
            device = emulator.frames()
            sensing = camera_sensing(problem, device, model, args.detector)
        else:
            assert calibration is not None, "a real camera has its calibration"
            device = CaptureFrames(args.camera, args.fps)
            frames = DetectedFrames(device, make_detector(args.detector, calibration))
            sensing = Sensing(frames, problem.model.axle_length, problem.model.motors, problem.wheel_pi.enabled)
        stack.enter_context(device.start())
        record = run_realtime(problem, controller, link, sensing, emulator.true_pose if emulator else None,
                              args.dithering)
    # Written on a link fault too: what was recorded before it is the user's.
    metrics = run_metrics(problem, args.controller, record.trajectory, "emulator" if args.emulate else "robot",
                          "truth" if args.emulate else "estimate")
    metrics["seed"] = args.seed
    summary = run_summary(record, sensing)
    with atomic_directory(out) as scratch:
        if record.interrupted:  # promptly: the records, not the figures
            record.trajectory.write_csv(scratch / "trajectory.csv")
            jsonio.write(scratch / "metrics.json", metrics)
        else:
            write_run(scratch, record.trajectory, metrics, f"{problem.name}: {args.controller} ({metrics['plant']})",
                      problem.arena, problem.obstacles)
        jsonio.write(scratch / "run.json", summary)
    print(jsonio.dumps(summary))
    if record.interrupted:
        state = "the robot was stopped" if record.robot_stopped else \
            "the robot's state is unknown (it may still be driving)"
        print(f"{PROG}: interrupted; {state}; the {record.samples} samples recorded are in {out}/", file=sys.stderr)
        return EXIT_INTERRUPTED
    if record.link_error is not None:
        state = "the robot was stopped" if record.robot_stopped else \
            "the robot's state is unknown (it may still be driving)"
        print(f"{PROG}: error: {record.link_error}; {state}; the {record.samples} samples recorded are in {out}/",
              file=sys.stderr)
        return 1
    print(f"wrote {out}/", file=sys.stderr)
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from .hardware.emulator import Faults, KheperaEmulator

    # The options were read within the Faults' own ranges, so the serving thread never meets a bad value.
    faults = Faults(drop_rate=args.drop, garble_rate=args.garble, extra_delay_s=args.delay)
    with KheperaEmulator(faults=faults, baudrate=args.baud) as emulator:
        print(emulator.port, flush=True)
        started = time.monotonic()
        while args.seconds is None or time.monotonic() - started < args.seconds:
            time.sleep(0.1)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(args.out)
    return 0


_COMMANDS = {
    "problems": _cmd_problems,
    "simulate": _cmd_simulate,
    "compare": _cmd_compare,
    "sweep": _cmd_sweep,
    "codegen": _cmd_codegen,
    "bench": _cmd_bench,
    "vision-demo": _cmd_vision_demo,
    "calibrate": _cmd_calibrate,
    "run": _cmd_run,
    "identify": _cmd_identify,
    "emulate": _cmd_emulate,
    "demo": _cmd_demo,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``nmpc-khepera``; returns the exit code."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # SIGTERM (kill, a batch system) takes the same clean way out: workers ended, the robot stopped.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    argv = _join_vector_options(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        # CasADi sometimes throws a signal's KeyboardInterrupt away, or hands it back as another error: the
        # checkpoint remembers the signal, so the command still ends with 130.
        with interrupt_checkpoints() as checkpoint:
            try:
                return _COMMANDS[args.command](args)
            except Exception as exc:
                if is_interrupt(exc):
                    raise KeyboardInterrupt from exc
                checkpoint()  # a signal became this error
                raise
    except NmpcKheperaError as exc:
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (``nmpc-khepera problems --show x | head``): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        # A file or folder that cannot be read or written (read-only, full, vanished): one line, no traceback.
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{PROG}: error: {where}{exc.strerror or _one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE


def _one_line(exc: BaseException) -> str:
    """An error's message folded onto one line (the CLI contract: one line per error)."""
    return " ".join(str(exc).split())
