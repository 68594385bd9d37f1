"""The closed form at the vehicle's size: the rate model's robust safe IC and eIC (3-D sets of a
few hundred facets per axis) with ragged cell tables, checked against SciPy's HiGHS.

    python experiments/rate_closed_form.py --out results/rate_closed_form [--samples 10000] [--quick]

For each kind (IC, eIC), axis and pair of ``icjax.quadrotor.designs(solver="closed_form")``:
the facets of the Minkowski sum, the most cells of one facet (the window a step reads), the
cells of all facets, the tables' size as stored (ragged) and as they were padded to the worst
facet; then ``c`` of the jitted, vmapped solve (`icjax.interpolate`) against HiGHS's LP
(`icjax._lp_loop.solve_pair_lp`) on ``--samples`` random ``(x, r)`` per axis (states around and
beyond ``Omega_v``, references inside it), and the batched solves per second at batch 4096 of
the closed form and of the warm-startless active set on the same samples, measured in one run.
Writes ``rate_closed_form.md`` and ``rate_closed_form.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import icjax  # noqa: E402
import icjax.embedded  # noqa: E402
from icjax import quadrotor  # noqa: E402
from icjax._lp_loop import solve_pair_lp  # noqa: E402
from icjax.examples import states_and_references  # noqa: E402
from icjax.reporting import machine, markdown_table  # noqa: E402

BATCH = 4096
CLOCK_HZ, PERIOD_S = 168e6, 0.01  # the Crazyflie 2.x's STM32F405; the position loop at 100 Hz


def padded_bytes(pair) -> int:
    """What the tables weighed padded to the worst facet: ``(J, C)`` cells of ``(n+1)(n+2) +
    n(n+2)`` reals and a validity byte, plus the facets' ``n + 2`` reals."""
    J, n = np.shape(pair.normals)
    C = pair.n_cells
    return int(J * C * (8 * ((n + 1) * (n + 2) + n * (n + 2)) + 1) + 8 * J * (n + 2))


def pair_sets(ctrl, level: int):
    """The sets and offsets of pair ``level`` (outer to inner; the outer set unshifted for pair 0):
    ``(outer, inner, outer_offset(r), inner_offset(r))``."""
    return ctrl.sets[level], ctrl.sets[level + 1], (lambda r: 0 * r) if level == 0 else (lambda r: r), lambda r: r


def solves_per_s(f, x, r, seconds: float = 2.0) -> float:
    """Median solves per second of ``f`` (jitted, batched) on the first `BATCH` samples."""
    xb, rb = jnp.asarray(x[:BATCH]), jnp.asarray(r[:BATCH])
    jax.block_until_ready(f(xb, rb))
    times, end = [], time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 3:
        t0 = time.perf_counter()
        jax.block_until_ready(f(xb, rb))
        times.append(time.perf_counter() - t0)
    return len(xb) / float(np.median(times))


def study(kind: str, count: int, done=lambda rows: None) -> list:
    t0 = time.perf_counter()
    closed = quadrotor.designs(N=100, kinds=(kind,), solver="closed_form")[kind]
    design_s = time.perf_counter() - t0
    active = quadrotor.designs(N=100, kinds=(kind,), solver="active_set")[kind]
    # The C step of both axes (float, the F405's): worst-case operations, the cycle model's share of
    # the period (`icjax.embedded.operation_budget`, no QEMU run) and the static data (the flash)
    budget = icjax.embedded.operation_budget(closed.controller, CLOCK_HZ, PERIOD_S)
    with tempfile.TemporaryDirectory() as tmp:
        data = icjax.export_c(closed.controller, tmp, name="rate_cf", precision="float")["data_bytes"]
    c_step = {"c_operations": budget.total_operations, "c_period_fraction": budget.fraction, "c_float_data_MB": data / 1e6}
    rows = []
    for a, axis in enumerate(("lateral", "vertical")):
        cf, aset = (closed.lateral, active.lateral) if a == 0 else (closed.vertical, active.vertical)
        x, r = states_and_references(cf.omega_low.vertices(), count, seed=a)
        decide = {
            s: jax.jit(jax.vmap(lambda x, r, c=c: icjax.interpolate(c, x, r).c))
            for s, c in (("closed_form", cf), ("active_set", aset))
        }
        rate = {s: solves_per_s(f, x, r) for s, f in decide.items()}
        for level, pair in enumerate(cf.pairs):
            outer, inner, po, io = pair_sets(cf, level)
            f = jax.jit(jax.vmap(lambda x, r, p=pair, po=po, io=io: p.solve(None, po(r), None, io(r), x, None)[:3]))
            c, _, feasible = (np.asarray(v) for v in f(jnp.asarray(x), jnp.asarray(r)))
            t1 = time.perf_counter()
            err, disagree, n_feasible, undecided = 0.0, 0, 0, 0
            for i in range(count):
                try:
                    ref = solve_pair_lp(outer, inner, x[i], po(r[i]), io(r[i]))
                except RuntimeError:  # HiGHS's status "unknown": no reference for this sample
                    undecided += 1
                    continue
                if (ref is not None) != bool(feasible[i]):
                    disagree += 1
                elif ref is not None:
                    n_feasible += 1
                    err = max(err, abs(float(c[i]) - float(ref[0])))
            stored = sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(pair))
            rows.append(
                {
                    "kind": kind,
                    "axis": axis,
                    "pair": level,
                    "design_s": design_s,
                    "facets": pair.n_facets,
                    "window": pair.n_cells,
                    "cells": pair.n_cells_total,
                    "stored_MB": stored / 1e6,
                    "padded_MB": padded_bytes(pair) / 1e6,
                    "samples": count,
                    "feasible": n_feasible,
                    "feasibility_disagreements": disagree,
                    "highs_undecided": undecided,
                    "max_c_error": err,
                    "highs_s": time.perf_counter() - t1,
                    "closed_form_solves_per_s": rate["closed_form"],
                    "active_set_solves_per_s": rate["active_set"],
                    **c_step,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            done(rows)
    return rows


def to_markdown(rows, meta, argv) -> str:
    header = ["kind", "axis", "pair", "facets", "window", "cells", "stored [MB]", "padded [MB]", "feasible / samples"]
    header += ["disagree", "HiGHS undecided", "max abs c err", "closed form [solves/s]", "active set [solves/s]"]
    table = [
        [r["kind"], r["axis"], r["pair"], r["facets"], r["window"], r["cells"], f"{r['stored_MB']:.2f}", f"{r['padded_MB']:.0f}"]
        + [f"{r['feasible']} / {r['samples']}", r["feasibility_disagreements"], r["highs_undecided"], f"{r['max_c_error']:.1e}"]
        + [f"{r['closed_form_solves_per_s']:.3g}", f"{r['active_set_solves_per_s']:.3g}"]
        for r in rows
    ]
    c_rows = {
        r["kind"]: [r["kind"], r["c_operations"], f"{100 * r['c_period_fraction']:.0f} %", f"{r['c_float_data_MB']:.2f}"]
        for r in rows
    }
    return "\n".join(
        [
            "# The closed form at the vehicle's size (rate model, robust safe designs)",
            "",
            f"`python experiments/rate_closed_form.py {' '.join(argv)}`; {meta['platform']}, {meta['cpus']} CPUs, "
            f"JAX {meta['jax']}, {meta['date']}.",
            "",
            *markdown_table(header, table, fmt=str),
            "",
            "*window*: the most cells of one facet (what a step reads at its active facet); *cells*: all facets' cells,",
            "the ragged tables' length; *padded*: the same tables padded to the worst facet, as they were stored before.",
            "*disagree*: samples where HiGHS and the closed form differ on feasibility; the error of c is over the samples",
            f"both call feasible. Solves per second: one jitted, vmapped `icjax.interpolate` at batch {BATCH} (the",
            "active set cold, without the closed loop's warm start), the pair's own solve for the c check.",
            "",
            "The C step of both axes in float (`icjax.export_c`): its worst-case operations (`icjax.operation_counts`),",
            f"their share of the {1e3 * PERIOD_S:.0f} ms period at {CLOCK_HZ / 1e6:.0f} MHz by the embedded bench's cycle model",
            "(`icjax.embedded.operation_budget`: an estimate, not a QEMU run) and its static data (flash; the F405 has 1 MB):",
            "",
            *markdown_table(["kind", "worst-case operations", "of the period", "data [MB]"], list(c_rows.values()), fmt=str),
            "",
        ]
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/rate_closed_form"))
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--kinds", nargs="+", default=["ic", "eic"], choices=["ic", "eic"])
    ap.add_argument("--quick", action="store_true", help="500 samples per axis, IC only")
    args = ap.parse_args(argv)
    count, kinds = (500, ["ic"]) if args.quick else (args.samples, args.kinds)
    count = max(count, BATCH) if not args.quick else count
    args.out.mkdir(parents=True, exist_ok=True)
    meta = machine()
    command = argv if argv is not None else sys.argv[1:]
    rows = []

    def write(new_rows):  # after every pair: a run cut short keeps what it measured
        (args.out / "rate_closed_form.json").write_text(json.dumps({"meta": meta, "rows": rows + new_rows}, indent=2))
        (args.out / "rate_closed_form.md").write_text(to_markdown(rows + new_rows, meta, command))

    for kind in kinds:
        rows += study(kind, count, write)
    write([])
    print(to_markdown(rows, meta, []))


if __name__ == "__main__":
    main()
