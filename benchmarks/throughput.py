"""Closed-loop simulation throughput: steps per second per core, and the scaling from 1 to 2 workers.

For the closed-form (``lmpc-thetaref``), QP (``lmpc-qp``), RTI (``nmpc-rti``) and EBCUF (``ebcuf-c``,
sampled) controllers on the ideal plant. Run ``python benchmarks/throughput.py``; the table is printed
and appended to ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import time

from _common import append_results

from nmpc_khepera.sweep import Experiment, RunSpec, run_experiment

CONTROLLERS = (("lmpc-thetaref", ()), ("lmpc-qp", ()), ("nmpc-rti", ()),
               ("ebcuf-c", ("controller.time_base=sampled",)))


def throughput(name: str, extra, runs: int, steps: int, workers: int) -> float:
    """Simulated steps per wall-clock second."""
    experiment = Experiment(f"throughput-{name}", "", tuple(
        RunSpec(f"r{i}", "sine", name, (f"steps={steps}", f"x0=0.0{i % 9},0.04,0.7", *extra)) for i in range(runs)))
    run_experiment(experiment, workers=1, progress=False) if workers == 1 else None  # warm caches and imports
    started = time.perf_counter()
    run_experiment(experiment, workers=workers, progress=False)
    return runs * steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    lines = ["| controller | steps/s, 1 worker | steps/s, 2 workers | scaling |", "|---|---:|---:|---:|"]
    for name, extra in CONTROLLERS:
        one = throughput(name, extra, args.runs, args.steps, 1)
        two = throughput(name, extra, args.runs, args.steps, 2)
        lines.append(f"| {name} | {one:.0f} | {two:.0f} | {two / one:.2f} |")
    table = "\n".join(lines)
    print(table)
    if not args.no_record:
        append_results("closed-loop throughput (benchmarks/throughput.py)", table)


if __name__ == "__main__":
    main()
