"""What every study reports with its numbers: the machine, tables, figures and timings.

The experiments under ``experiments/`` are thin drivers over the library; the pieces they share
live here, importable by a user's own study the same way:

* `machine`: the platform, Python and JAX versions, the date (and tool versions on request);
* `Results`: a JSON record rewritten after every addition, so a run that fails halfway keeps
  what it measured;
* `markdown_table`, `write_table`: the tables of the reports (Markdown, and CSV beside);
* `save_figure`: a Matplotlib figure laid out, written as PNG and closed;
* `step_latency`: the latency of one jitted `icjax.step` called from Python;
* `c_step_ns`: the time per call of the generated C step, compiled by the host's ``cc`` with a
  timing harness.

Times are wall-clock times on a possibly shared machine: compare them as ratios within one run.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

__all__ = [
    "machine",
    "tool_version",
    "Results",
    "short",
    "markdown_table",
    "write_table",
    "save_figure",
    "step_latency",
    "c_step_ns",
]


def tool_version(cmd) -> str:
    """The first line ``cmd`` (e.g. ``["cc", "--version"]``) prints, or ``"unavailable"``."""
    try:
        return subprocess.run(cmd, capture_output=True, text=True).stdout.splitlines()[0].strip()
    except (OSError, IndexError):
        return "unavailable"


def machine(tools: dict | None = None) -> dict:
    """The platform, processor, CPU count, Python and JAX versions and the UTC date; with
    ``tools={"name": [command, "--version"]}`` also those tools' versions (`tool_version`)."""
    out = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return {**out, **{name: tool_version(cmd) for name, cmd in (tools or {}).items()}}


def _to_json(o):
    """NumPy scalars and arrays as JSON numbers and lists."""
    return np.asarray(o).tolist()


class Results:
    """Everything measured so far, rewritten to ``out/results.json`` after every `put`.

    ``Results(out, meta)`` starts the record with ``{"meta": meta}`` (typically `machine`);
    ``put(key, value, file=None)`` adds an entry (and writes ``value`` alone to ``out/file``).
    NumPy scalars and arrays are written as numbers and lists."""

    def __init__(self, out, meta: dict, indent: int = 2):
        self.out, self.data, self.indent = Path(out), {"meta": meta}, indent

    def put(self, key, value, file=None):
        self.data[key] = value
        if file:
            (self.out / file).write_text(json.dumps(value, indent=self.indent, default=_to_json))
        (self.out / "results.json").write_text(json.dumps(self.data, indent=self.indent, default=_to_json))


def short(v) -> str:
    """A table cell: floats to 4 significant digits, anything else as ``str``."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown_table(header, rows, fmt=short) -> list:
    """The lines of a Markdown table, each cell formatted by ``fmt``."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(fmt(c) for c in r) + " |" for r in rows
    ]


def write_table(out, name: str, header: list, rows: list, title: str, notes: str = "") -> None:
    """``out/name.csv`` (the raw rows) and ``out/name.md`` (a heading, the table, ``notes``)."""
    out = Path(out)
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    lines = [f"## {title}", "", *markdown_table(header, rows)]
    (out / f"{name}.md").write_text("\n".join(lines) + ("\n\n" + notes if notes else "") + "\n")


def save_figure(fig, path, dpi: int = 150) -> None:
    """Lay out, write as PNG and close a Matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def step_latency(ctrl, r, dtype=np.float64) -> np.ndarray:
    """Latencies [s] of one jitted `icjax.step` called from Python along ``r`` (dispatch
    included), as on hardware; the first pass warms up the dispatch caches, the second is timed.
    The controller is closed over (compiled in as constants), as a deployed loop would do; the
    plant is the controller's linear model."""
    from . import _online

    step = jax.jit(lambda state, x: _online.step(ctrl, state, x))
    A, B = np.asarray(ctrl.A, dtype), np.asarray(ctrl.B, dtype)
    times = []
    for rep in range(2):
        state, x = _online.init(ctrl, r.astype(dtype)), np.zeros(A.shape[0], dtype)
        for _ in range(len(r) - 1):
            t0 = time.perf_counter()
            u, state, _ = step(state, x)
            u = np.asarray(u)
            if rep:
                times.append(time.perf_counter() - t0)
            x = A @ x + B @ u
    return np.asarray(times)


def c_step_ns(ctrl, precision: str, repeats: int, workdir, harness: str, cc: str = "cc") -> dict:
    """`icjax.export_c` of ``ctrl`` (as ``ctrl.h``/``ctrl.c``) into ``workdir``, compiled
    (``cc -std=c99 -O2``) with a timing ``harness``: C source with ``%(repeats)d`` that prints
    one mean time per call [ns] for each repeat. Returns the median and minimum over the
    repeats [ns], the data size and the worst-case operation count."""
    from ._export_c import export_c

    workdir = Path(workdir)
    out = export_c(ctrl, workdir, name="ctrl", precision=precision)
    (workdir / "harness.c").write_text(harness % {"repeats": repeats})
    exe = workdir / "bench"
    subprocess.run(
        [cc, "-std=c99", "-O2", str(out["source"]), str(workdir / "harness.c"), "-o", str(exe), "-lm"],
        check=True,
        capture_output=True,
        text=True,
    )
    res = subprocess.run([str(exe)], check=True, capture_output=True, text=True)
    t = np.array([float(v) for v in res.stdout.split()])
    return {
        "ns_median": float(np.median(t)),
        "ns_min": float(t.min()),
        "data_bytes": out["data_bytes"],
        "operations": out["operations"],
    }
