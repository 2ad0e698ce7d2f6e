"""Shared helpers of the benchmark harnesses: statistics and the RESULTS.md record."""

from __future__ import annotations

import datetime
import os
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).with_name("RESULTS.md")


def stats_us(samples) -> tuple[float, float]:
    """Median and 99th percentile of durations in seconds, as microseconds."""
    samples = np.asarray(samples)
    return float(np.median(samples) * 1e6), float(np.percentile(samples, 99) * 1e6)


def machine() -> str:
    """CPU model, core count, Python and the versions of the numeric packages."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = ", ".join(f"{name} {metadata.version(name)}" for name in ("casadi", "numpy", "scipy", "osqp"))
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {versions}"


def append_results(title: str, table: str) -> None:
    """Append a dated section with the machine and the table to RESULTS.md."""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = f"\n## {title}\n\n{stamp} · {machine()}\n\n{table}\n"
    if not RESULTS.exists():
        RESULTS.write_text("# Benchmark results\n\nEach harness appends its latest table here.\n")
    with open(RESULTS, "a") as handle:
        handle.write(section)
