"""Nanoseconds per step of the generated C code, beside a jitted JAX step and the default MPC.

    python experiments/bench_c.py --out results [--quick]

For each controller of the paper's example (IC, eIC, saturated LQR, each safe and not) in double
and float: ``icjax.export_c``, then a C timing harness (compiled with ``cc -std=c99 -O2``) runs the
sine closed loop of eq. (47) repeatedly and reports the median over repeats of the time per
``NAME_step`` call (``clock_gettime``, the plant update excluded). In the same run: the latency of
one jitted ``icjax.step`` called from Python (dispatch included) and the median per-step solve
time of the MPC (`icjax.MPC(problem)`, horizon 150, shrinking). Also the generated data sizes and the
worst-case operation counts. Writes ``bench_c.md`` and ``bench_c.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import icjax  # noqa: E402
from icjax.reporting import c_step_ns, machine, step_latency  # noqa: E402

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <math.h>
#include <time.h>
#include "ctrl.h"
typedef ctrl_real T;
static const T A[2][2] = {{1, 1}, {0, 1}};
static const T B[2] = {1, 0.3};
#define M 150
#define REPEATS %(repeats)d

int main(void)
{
    static T ref[M + 1 + CTRL_NP][2];
    T times[REPEATS], sink = 0;
    int k, rep, i, l;
    for (k = 0; k <= M; ++k) { ref[k][0] = (T)(10.0 * sin(9.0 * 3.14159265358979323846 * k / M)); ref[k][1] = 0; }
    for (rep = 0; rep < REPEATS; ++rep) {
        T x[2] = {0, 0}, u[1], preview[(CTRL_NP + 1) * 2];
        double ns = 0;
        for (k = 0; k < M; ++k) {
            struct timespec t0, t1;
            for (l = 0; l <= CTRL_NP; ++l)
                for (i = 0; i < 2; ++i) preview[l * 2 + i] = ref[k + l][i];
            clock_gettime(CLOCK_MONOTONIC, &t0);
            ctrl_step(x, preview, u);
            clock_gettime(CLOCK_MONOTONIC, &t1);
            ns += (t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec);
            {
                T x0 = A[0][0] * x[0] + A[0][1] * x[1] + B[0] * u[0];
                x[1] = A[1][0] * x[0] + A[1][1] * x[1] + B[1] * u[0];
                x[0] = x0;
            }
            sink += u[0];
        }
        times[rep] = (T)(ns / M);
    }
    for (rep = 0; rep < REPEATS; ++rep) printf("%%.3f\n", (double)times[rep]);
    fprintf(stderr, "%%g\n", (double)sink);
    return 0;
}
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if shutil.which("cc") is None:
        raise SystemExit("no C compiler (cc) on this machine")
    repeats = 20 if args.quick else 200
    p = icjax.paper_problem()
    designs = {"IC": icjax.design_ic, "eIC": icjax.design_eic, "LQR (saturated)": icjax.design_lqr}
    r = icjax.references.sine(150)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, design in designs.items():
            for safe in (False, True):
                ctrl = design(p, safe=safe)
                row = {"controller": name + (" safe" if safe else "")}
                for precision in ("double", "float"):
                    work = Path(tmp) / f"{len(rows)}-{precision}"
                    work.mkdir()
                    row[precision] = c_step_ns(ctrl, precision, repeats, work, HARNESS)
                row["jax_step_us"] = float(np.median(step_latency(ctrl, r)) * 1e6)
                rows.append(row)
                print(row, flush=True)
    mpc = icjax.MPC(p)
    mpc.prepare(150)
    mpc_times = np.concatenate([mpc.simulate(np.zeros(2), r).solve_time for _ in range(3 if args.quick else 10)])
    mpc_us = float(np.median(mpc_times) * 1e6)
    meta = {
        "command": " ".join(["python", *sys.argv]),
        "machine": machine(),
        "repeats": repeats,
        "cc": subprocess.run(["cc", "--version"], capture_output=True, text=True).stdout.splitlines()[0],
    }
    lines = [
        "# bench_c: the generated C step against a jitted JAX step and the default MPC",
        "",
        f"Command: `{meta['command']}`  ",
        f"Machine: {meta['machine']['platform']}, {meta['machine']['cpus']} CPUs; {meta['cc']}; `cc -std=c99 -O2`  ",
        f"Date: {meta['machine']['date']}",
        "",
        f"Paper example, sine reference (47), 150 steps; C: median over {repeats} closed loops of the mean time "
        "per `NAME_step` call (the preview copy and the plant update not timed). JAX: one jitted `icjax.step` "
        f"called from Python (dispatch included), median over a run. MPC: `icjax.MPC(problem)` (DAQP, condensed), horizon 150 shrinking, "
        f"median solver time per step over the runs: **{mpc_us:.1f} us**.",
        "",
        "| controller | C double [ns/step] | C float [ns/step] | data double / float [bytes] | worst-case ops | JAX jit step [us] | MPC / C double |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        d, f = row["double"], row["float"]
        lines.append(
            f"| {row['controller']} | {d['ns_median']:.0f} | {f['ns_median']:.0f} | {d['data_bytes']} / {f['data_bytes']} | "
            f"{d['operations']} | {row['jax_step_us']:.1f} | {mpc_us * 1e3 / d['ns_median']:.0f}x |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_c.md").write_text(text)
    (args.out / "bench_c.json").write_text(json.dumps({"meta": meta, "rows": rows, "mpc_step_us": mpc_us}, indent=1))


if __name__ == "__main__":
    main()
