"""The fast path side by side: IPOPT, fatrop, sqpmethod, the RTIs (Python, C library, C main), LMPC, EKF.

Run ``python benchmarks/nmpc.py`` (or ``nmpc-khepera bench``); the table is
printed and appended to ``benchmarks/RESULTS.md``. See ``nmpc_khepera.bench``.
"""

from __future__ import annotations

import argparse
import sys

from _common import append_results

from nmpc_khepera.bench import run_bench, table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", default="10,20,50,100")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    rows = run_bench([int(n) for n in args.horizons.split(",")], args.steps,
                     progress=lambda line: print(line, file=sys.stderr))
    text = table(rows)
    print(text)
    if not args.no_record:
        append_results("The fast path: NMPC, RTI, LMPC and EKF per step (benchmarks/nmpc.py)", text)


if __name__ == "__main__":
    main()
