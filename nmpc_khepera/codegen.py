"""Compile generated C solvers, cache them and load them; what to generate is each controller's.

A controller that can be compiled has ``export(problem) -> Export``: the
CasADi functions (or a generator of its own, OSQP's), the library's name,
the cache key's inputs, and what a C ``main`` and the README need. This
module knows no controller: :func:`load` gives the compiled functions of an
:class:`Export` (``controller.compiled=true``), :func:`load_shared` opens with
ctypes the library of one whose C comes from a generator of its own (OSQP's), :func:`write_package` writes
its sources, library, ``main`` and README (``nmpc-khepera codegen``).

Compiled libraries link only what the casadi wheel ships (DAQP for
bounded QP steps). They are cached by :mod:`nmpc_khepera.cache`, in an entry
named by a hash of what the generated code depends on (the prediction model,
horizon, weights, limits and solver options, the controller settings, the
CasADi and generator versions), not of run-only settings such as ``steps``,
``x0``, the reference or the plant.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import enum
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import casadi as ca

from .cache import cache_root, cached_library
from .errors import NmpcKheperaError
from .interrupts import interrupt_checkpoints
from .problem import Problem

#: Bumped when the generated code changes shape, so old cache entries are not reused.
GENERATOR_VERSION = 2
#: Problem fields the generated solvers never read: labels, the run's start, length and reference (it enters
#: as a parameter), the plant and its settings, and the raw controller dict (it enters parsed, as params).
#: The obstacles and the arena's walls enter as parameters too: the code depends only on how many obstacle
#: slots there are and whether there are walls, which the controller puts in its Export's ``kind``.
RUN_ONLY_FIELDS = frozenset({"name", "description", "reference", "x0", "steps", "u0", "plant", "mismatch", "ideal",
                             "twin", "wheel_pi", "controller", "tuning", "obstacles", "arena"})


class CodegenError(NmpcKheperaError):
    """Code generation or compilation failed, or no C compiler was found."""


def find_compiler() -> str:
    """The C compiler: ``$CC``, else the first of cc, gcc, clang on the PATH."""
    if os.environ.get("CC"):
        path = shutil.which(os.environ["CC"])
        if not path:
            raise CodegenError(f"codegen: CC={os.environ['CC']} is not an executable C compiler; "
                               f"unset CC or point it at gcc or clang")
        return path
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    raise CodegenError("codegen: no C compiler found (looked for cc, gcc, clang); install gcc or set CC")


def _compiler_label(compiler: str) -> str:
    """How an error names the compiler: ``CC=…`` when it came from the environment."""
    return f"CC={os.environ['CC']}" if os.environ.get("CC") else f"the C compiler {Path(compiler).name}"


def casadi_paths() -> tuple[Path, Path]:
    """The casadi wheel's include and library folders (DAQP, HPIPM, OSQP, BLASFEO live there)."""
    root = Path(ca.__file__).parent
    return root / "include", root


def _jsonable(value):
    if dataclasses.is_dataclass(value):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float):
        return repr(value)
    return value


def artefact_key(kind: str, problem: Problem, params) -> str:
    """Hash of everything the generated code depends on (not :data:`RUN_ONLY_FIELDS`)."""
    fields = {f.name: _jsonable(getattr(problem, f.name)) for f in dataclasses.fields(problem)
              if f.name not in RUN_ONLY_FIELDS}
    settings = {"kind": kind, "generator": GENERATOR_VERSION, "casadi": ca.CasadiMeta.version(), "problem": fields,
                "params": _jsonable(params)}
    text = json.dumps(settings, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def generate_c(functions: Sequence[ca.Function], name: str, directory: Path) -> tuple[Path, Path]:
    """Write ``name.c`` and ``name.h`` with the given functions into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    for function in functions:
        generator.add(function)
    generator.generate(str(directory) + os.sep)
    return directory / f"{name}.c", directory / f"{name}.h"


class Output(enum.Enum):
    """What the compiler makes."""

    OBJECT = "object"
    SHARED = "shared"
    EXECUTABLE = "executable"


#: -O2: as fast as -O3 on the generated code here, and a quarter quicker to compile.
OPTIMISATION = "-O2"


def _run_compiler(command: Sequence[str], compiler: str) -> tuple[int, str]:
    """Run the compiler; return its exit code and stderr. An interrupt ends it, with every process it started."""
    try:
        # Its own process group: killing only the driver would leave cc1, as or ld running.
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True)
    except OSError as exc:
        raise CodegenError(f"codegen: {_compiler_label(compiler)} cannot be run ({exc.strerror})") from None
    with process:
        try:
            _, errors = process.communicate()
        except BaseException:  # KeyboardInterrupt: SIGINT, or SIGTERM as the CLI raises it
            with contextlib.suppress(ProcessLookupError):  # it may have ended just now
                os.killpg(process.pid, signal.SIGKILL)
            raise
    return process.returncode, errors


def compile_c(sources: Sequence[Path], output: Path, kind: Output = Output.SHARED,
              libraries: Sequence[str] = ("daqp",), extra_include: Sequence[Path] = (), hidden: bool = False) -> Path:
    """Compile C sources (or objects) with the system compiler, against the casadi wheel's headers and libraries.

    ``hidden`` hides every symbol but those the sources mark ``__attribute__((visibility("default")))``.
    """
    compiler = find_compiler()
    include, lib = casadi_paths()
    command = [compiler, OPTIMISATION, "-fPIC", *(["-fvisibility=hidden"] if hidden else []), *map(str, sources),
               "-o", str(output), f"-I{include}", *(f"-I{d}" for d in extra_include)]
    if kind is Output.OBJECT:
        command.insert(1, "-c")
    else:
        command += [f"-L{lib}", *(f"-l{name}" for name in libraries), "-lm", f"-Wl,-rpath,{lib}"]
        if kind is Output.SHARED:
            command.insert(1, "-shared")
    returncode, errors = _run_compiler(command, compiler)
    if returncode != 0:
        last = (errors.strip().splitlines() or ["(no output)"])[-1]
        raise CodegenError(f"codegen: {_compiler_label(compiler)} failed on {Path(sources[0]).name} "
                           f"(exit {returncode}): {last}")
    if not output.is_file():
        raise CodegenError(f"codegen: {_compiler_label(compiler)} exited 0 but wrote no {output.name}")
    return output


def check_compiler(folder: Path) -> None:
    """Compile a one-line C file in ``folder``, so a broken compiler fails in an instant and before any notice."""
    probe = folder / "probe.c"
    probe.write_text("int nmpc_khepera_probe;\n")
    try:
        compile_c([probe], folder / "probe.o", Output.OBJECT)
    finally:
        probe.unlink()
        (folder / "probe.o").unlink(missing_ok=True)


def load_library(key: str, name: str, build: Callable[[], Sequence[ca.Function]],
                 functions: Sequence[str]) -> list[ca.Function]:
    """The named functions of the cached library ``lib<name>.so`` for ``key``, built by ``build`` when needed."""

    def compile_into(library: Path) -> None:
        with interrupt_checkpoints() as checkpoint:
            check_compiler(library.parent)
            # Tens of seconds of silence would look like a hang: say what is happening, once the compiler works.
            print(f"nmpc-khepera: generating and compiling {name} (first use; cached in {cache_root()})",
                  file=sys.stderr)
            generated = build()
            checkpoint()
            source, _ = generate_c(generated, name, library.parent)
            checkpoint()
            compile_c([source], library)

    with cached_library(key, f"lib{name}.so", compile_into) as library:
        try:
            return [ca.external(function, str(library)) for function in functions]
        except RuntimeError as exc:
            raise CodegenError(f"codegen: cannot load {cache_root() / key / library.name}: "
                               f"{str(exc).strip().splitlines()[-1]}") from None


@dataclass(frozen=True)
class Sources:
    """C sources a generator other than CasADi's wrote (OSQP's): what to list, compile and include."""

    listed: tuple[Path, ...]
    c_files: tuple[Path, ...]
    includes: tuple[Path, ...] = ()


@dataclass(frozen=True)
class MainProgram:
    """A C ``main`` linked with the generated functions: its text, and the executable's name."""

    source: Callable[[], str]
    executable: str


@dataclass(frozen=True)
class Export:
    """What a compiled controller generates: its ``export(problem)`` returns one.

    Parameters
    ----------
    library : str
        The base name: ``<library>.c``, ``<library>.h``, ``lib<library>.so``.
    kind, problem, params
        The cache key's inputs (:func:`artefact_key`); ``params`` are those of
        the plain (not compiled) controller.
    readme : callable
        ``readme(files) -> str``, the package's README.md given every file
        written (README.md last).
    functions : callable, optional
        The CasADi functions the library holds, built when needed.
    loads : tuple of str
        The names :func:`load` returns, in order.
    package_functions : callable, optional
        Further CasADi functions of the package only (what its ``main`` calls).
    main : MainProgram, optional
        A C ``main`` compiled against the generated functions.
    sources : callable, optional
        ``sources(folder) -> Sources`` for a generator of its own, instead of ``functions``.
    libraries : tuple of str
        What the library links (the casadi wheel's).
    """

    library: str
    kind: str
    problem: Problem
    params: Any
    readme: Callable[[Sequence[Path]], str]
    functions: Callable[[], Sequence[ca.Function]] | None = None
    loads: tuple[str, ...] = ()
    package_functions: Callable[[], Sequence[ca.Function]] = lambda: ()
    main: MainProgram | None = None
    sources: Callable[[Path], Sources] | None = None
    libraries: tuple[str, ...] = ("daqp",)

    @property
    def key(self) -> str:
        """The cache entry's name."""
        return artefact_key(self.kind, self.problem, self.params)


def load(export: Export) -> list[ca.Function]:
    """The :attr:`Export.loads` functions of the cached library, compiled on first use."""
    if export.functions is None:
        raise CodegenError(f"codegen: {export.library} is not a CasADi library and cannot be loaded")
    return load_library(export.key, export.library, export.functions, export.loads)


def load_shared(export: Export) -> ctypes.CDLL:
    """The cached ``lib<library>.so`` of an :class:`Export` with its own generator (``sources``: OSQP's), via ctypes.

    Compiled on first use and cached like :func:`load`, but with every symbol hidden except those the
    sources mark ``__attribute__((visibility("default")))``: the generated OSQP then calls its own
    functions, never those of the ``osqp`` Python module or of another loaded copy (same names, other
    structs). Each call opens a fresh private copy of the cached file, so each caller gets its own
    static workspace (the generated solver's state).

    Raises
    ------
    CodegenError
        ``export`` has no ``sources``, no compiler works, or the library cannot be loaded.
    """
    if export.sources is None:
        raise CodegenError(f"codegen: {export.library} is a CasADi library: use load")
    sources = export.sources
    name = export.library

    def compile_into(library: Path) -> None:
        with interrupt_checkpoints() as checkpoint:
            check_compiler(library.parent)
            print(f"nmpc-khepera: generating and compiling {name} (first use; cached in {cache_root()})",
                  file=sys.stderr)
            generated = sources(library.parent)
            checkpoint()
            compile_c(generated.c_files, library, Output.SHARED, export.libraries, generated.includes, hidden=True)

    with cached_library(export.key, f"lib{name}.so", compile_into) as library:
        try:
            return ctypes.CDLL(str(library))
        except OSError as exc:
            raise CodegenError(f"codegen: cannot load {cache_root() / export.key / library.name}: "
                               f"{str(exc).strip().splitlines()[-1]}") from None


def write_package(export: Export, out: Path) -> list[Path]:
    """The C sources, library (and ``main``, executable) and README.md of ``export`` in ``out``; the files written."""
    name = export.library
    if export.sources is not None:
        generated = export.sources(out)
        library = compile_c(generated.c_files, out / f"lib{name}.so", libraries=export.libraries,
                            extra_include=generated.includes)
        files = [*generated.listed, library]
    else:
        assert export.functions is not None, "an Export has functions or sources"
        source, header = generate_c([*export.functions(), *export.package_functions()], name, out)
        if export.main is None:
            files = [source, header, compile_c([source], out / f"lib{name}.so", libraries=export.libraries)]
        else:
            # One object for the library and the executable: the C file is compiled once.
            obj = compile_c([source], out / f"{name}.o", Output.OBJECT)
            library = compile_c([obj], out / f"lib{name}.so", libraries=export.libraries)
            main = out / "main.c"
            main.write_text(export.main.source())
            executable = compile_c([main, obj], out / export.main.executable, Output.EXECUTABLE,
                                   libraries=export.libraries)
            obj.unlink()
            files = [source, header, library, main, executable]
    readme = out / "README.md"
    files.append(readme)
    readme.write_text(export.readme(files))
    return files
