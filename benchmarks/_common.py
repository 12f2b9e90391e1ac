"""Shared plumbing of the benchmark scripts: JSON + markdown output, machine facts."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def reference_kernel_ms(repeats: int = 3) -> dict:
    """A fixed workload timed on this machine now (median ms of ``repeats``): a 1 M-iteration
    Python loop and a NumPy sort of 1 M floats. Hosts differ several-fold; quoting these
    beside an absolute figure lets a reader scale it to their own machine."""
    import numpy as np

    def loop() -> None:
        x = 0
        for i in range(1_000_000):
            x += i

    data = np.random.default_rng(0).random(1_000_000)

    def med(fn) -> float:
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1e3)
        return round(statistics.median(times), 1)

    return {"python_loop_1m": med(loop), "numpy_sort_1m": med(lambda: np.sort(data))}


def machine() -> dict:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
        ).stdout.strip()
    except OSError:
        commit = ""
    return {
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M"),
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "commit": commit,
        "reference_kernel_ms": reference_kernel_ms(),
    }


def write_results(
    json_path: str | Path,
    payload: Mapping,
    table_rows: Sequence[Sequence],
    header: Sequence[str],
    title: str,
    notes: Sequence[str] = (),
) -> Path:
    """Write ``payload`` (plus machine facts) as JSON and a markdown table beside it, with
    ``notes`` (paragraphs) under the table."""
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    data = dict(payload)
    data.setdefault("machine", machine())
    data["machine"].setdefault("reference_kernel_ms", reference_kernel_ms())
    data["reference_kernel_ms"] = data["machine"]["reference_kernel_ms"]
    json_path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    md = [f"# {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(str(c) for c in row) + " |" for row in table_rows]
    for note in notes:
        md += ["", note]
    m = data["machine"]
    ref = data["reference_kernel_ms"]
    md += [
        "",
        f"Measured {m['date_utc']} UTC on {m['cpus']} CPUs (1-min load {m['load_avg_1min']:.1f}), "
        f"Python {m['python']}, commit {m['commit']}. Reference kernel on this machine in "
        f"the same run: a 1 M-iteration Python loop {ref['python_loop_1m']} ms, a NumPy sort "
        f"of 1 M floats {ref['numpy_sort_1m']} ms.",
    ]
    md_path = json_path.with_suffix(".md")
    md_path.write_text("\n".join(md) + "\n")
    return md_path
