"""Shared plumbing of the benchmark scripts: JSON + markdown output, machine facts."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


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
    json_path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    md = [f"# {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(str(c) for c in row) + " |" for row in table_rows]
    for note in notes:
        md += ["", note]
    m = data["machine"]
    md += [
        "",
        f"Measured {m['date_utc']} UTC on {m['cpus']} CPUs (1-min load {m['load_avg_1min']:.1f}), "
        f"Python {m['python']}, commit {m['commit']}.",
    ]
    md_path = json_path.with_suffix(".md")
    md_path.write_text("\n".join(md) + "\n")
    return md_path
