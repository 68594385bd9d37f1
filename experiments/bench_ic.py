"""Throughput and latency of the JAX controllers on the paper's example (a benchmark, not a test).

    python experiments/bench_ic.py --out results [--quick]

Controller-steps per second of ``simulate_batch`` (IC, eIC, safe IC, saturated LQR) for batch
sizes 1, 64, 1024, 8192 (sine-family references, 150 steps), in float64 and float32, on one
JAX device and, in a second process, with the batch sharded by ``sweep`` over as many host
devices as there are cores; and the per-step latency of one trajectory (a jitted step called
from Python). Writes ``bench_ic.md`` and ``bench_ic.json`` into ``--out``.

First, the scaling table (``--scaling-only`` for just that, into ``bench_scaling.{md,json}``):
IC with the closed form and with the warm-started active set for n = 2 .. 8 (the paper's example,
integrator chains with ``nest="shrink"``, a random 5-D plant), facets/cells, design time,
steps/s at batch 8192, one step's latency, pivots per step, and the default MPC's time per step.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

if "--devices" in sys.argv:  # must be set before JAX starts (child process only)
    k = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={k}"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import icjax  # noqa: E402
from icjax.reporting import machine, step_latency  # noqa: E402

BATCHES = (1, 64, 1024, 8192)


def throughput(ctrl, batch: int, dtype, seconds: float, sharded: bool, compiled_in: bool = False) -> float:
    """Median controller-steps/s over repeated calls of the jitted batched closed loop (the
    dtype of the inputs decides the dtype of the loop). ``compiled_in``: the controller is
    closed over, so its arrays are constants of the compiled loop (one compile per design)."""
    rng = np.random.default_rng(0)
    refs, _ = icjax.references.random_references(rng, batch, N=150, domain=ctrl.omega_low)
    x0j, refj = jnp.zeros((batch, 2), dtype), jnp.asarray(refs, dtype)
    devices = jax.devices()
    if sharded and batch % len(devices) == 0:  # what icjax.sweep does, inputs placed once (not timed)
        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        x0j, refj = jax.device_put(x0j, sharding), jax.device_put(refj, sharding)
    if compiled_in:
        loop = jax.jit(lambda x0, r: icjax.simulate_batch(ctrl, x0, r).x)
        run = lambda: loop(x0j, refj)
    else:
        run = lambda: icjax.simulate_batch(ctrl, x0j, refj).x
    run().block_until_ready()  # compile
    times, t_end = [], time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < 3:
        t0 = time.perf_counter()
        run().block_until_ready()
        times.append(time.perf_counter() - t0)
    return batch * 150 / float(np.median(times))


def latency(ctrl, dtype) -> dict:
    """Per-step latency of one trajectory: a jitted ``icjax.step`` called from Python."""
    times = np.concatenate([step_latency(ctrl, icjax.references.sine(150), dtype) for _ in range(2)])
    return {"median_us": float(np.median(times) * 1e6), "max_us": float(np.max(times) * 1e6)}


def measure(quick: bool, sharded: bool) -> dict:
    problem = icjax.paper_problem()
    ctrls = {
        "IC": icjax.design_ic(problem),
        "eIC": icjax.design_eic(problem),
        "IC safe": icjax.design_ic(problem, safe=True),
        "LQR (saturated)": icjax.design_lqr(problem),
    }
    seconds = 0.3 if quick else 2.0
    batches = (1, 64) if quick else BATCHES
    rows = []
    configs = [(name, dtype, False) for name in ctrls for dtype in (jnp.float64, jnp.float32)]
    configs += [("IC", jnp.float64, True), ("eIC", jnp.float64, True)]
    for name, dtype, compiled_in in configs:
        ctrl = ctrls[name]
        if quick and (dtype == jnp.float32 or compiled_in) and name != "IC":
            continue
        label = name + (" (compiled in)" if compiled_in else "")
        row = {"controller": label, "dtype": dtype.__name__, "devices": len(jax.devices())}
        for b in batches:
            row[f"batch {b}"] = throughput(ctrl, b, dtype, seconds, sharded, compiled_in)
        if not sharded and not compiled_in:
            row.update({f"latency {k}": v for k, v in latency(ctrl, dtype).items()})
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows}


def scaling_plants(quick: bool):
    """The paper's example, integrator chains (nest="shrink") and the issue's random plant, n = 2 .. 8."""
    from icjax.examples import integrator_chain, random_plant, weights

    yield "paper example", icjax.paper_problem(), {}, np.eye(2)[0], 150
    for n in (3, 4) if quick else (3, 4, 5, 6, 8):
        yield f"chain n = {n}", integrator_chain(n), dict(low=(np.eye(n), 10.0 * np.eye(1))), np.eye(n)[0], 60
    if not quick:
        q = random_plant(5, 1, 5)
        hi, lo = weights(q)
        yield "random n = 5", q, dict(high=hi, low=lo), np.ones(5) / np.sqrt(5.0), 60


def scaling(quick: bool) -> list:
    """Per-step cost of the closed form and the active set against the state size, and MPC's."""
    batch = 1024 if quick else 8192
    rows = []
    for plant, problem, kw, direction, M in scaling_plants(quick):
        n = problem.n
        solvers = ("closed_form", "active_set") if n <= 4 else ("active_set",)
        for solver in solvers:
            t0 = time.perf_counter()
            try:
                ctrl = icjax.design_ic(problem, solver=solver, **kw)
            except ValueError as err:
                rows.append({"plant": plant, "n": n, "solver": solver, "error": str(err)[:120]})
                continue
            design_s = time.perf_counter() - t0
            family = icjax.references.paper_family(
                ctrl.domain, N=M, starts="inside", direction=direction, amplitude=(0.5, 3.0), level=(-1.0, 1.0)
            )
            x0, refs = jax.jit(jax.vmap(family))(jax.random.split(jax.random.key(0), batch))
            loop = jax.jit(lambda a, b, c=ctrl: icjax.simulate_batch(c, a, b))
            tr = loop(x0, refs)
            jax.block_until_ready(tr.x)
            times = []
            for _ in range(3):
                t1 = time.perf_counter()
                jax.block_until_ready(loop(x0, refs).x)
                times.append(time.perf_counter() - t1)
            print(f"  {plant} {solver}: design and loop {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
            lat = step_latency(ctrl, np.asarray(refs[0]))
            rows.append(
                {
                    "plant": plant,
                    "n": n,
                    "solver": solver,
                    "batch": batch,
                    "design_s": design_s,
                    "sets": f"{ctrl.omega_low.n_facets} / {ctrl.omega_high.n_facets}",
                    "facets": ctrl.pair.n_facets if solver == "closed_form" else None,
                    "cells": ctrl.pair.n_cells if solver == "closed_form" else None,
                    "lambda": float(ctrl.scales[1]),
                    "steps_per_s": batch * M / float(np.median(times)),
                    "latency_us": float(np.median(lat) * 1e6),
                    "pivots_mean": float(np.mean(np.asarray(tr.pivots))),
                    "pivots_max": int(np.max(np.asarray(tr.pivots))),
                    "pivot_limit_steps": int(np.sum(np.asarray(tr.max_pivots))),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
        if any(r["plant"] == plant and "error" not in r for r in rows):  # MPC on the same runs
            t_mpc = time.perf_counter()
            mpc = icjax.MPC(problem)
            mpc.prepare(M)
            st = np.concatenate(
                [mpc.simulate(np.asarray(x0[i]), np.asarray(refs[i])).solve_time for i in range(1 if quick else 5)]
            )
            print(f"  MPC on {plant}: {time.perf_counter() - t_mpc:.1f} s", file=sys.stderr, flush=True)
            for r in rows:
                if r["plant"] == plant:
                    r["mpc_step_us"] = float(np.median(st) * 1e6)
                    r["mpc_solver"] = f"{mpc.solver}, {mpc.formulation}"
    return rows


def scaling_markdown(rows) -> str:
    head = (
        "\n## Scaling with the state size: closed form against active set (IC)\n\n"
        f"Batch {max(r.get('batch', 0) for r in rows)} of random references and starts inside Omega_v (`paper_family`), the controller compiled "
        "in; latency: one jitted `icjax.step` from Python; MPC: `icjax.MPC(problem)` (its default solver and "
        "formulation), the plant's horizon (shrinking), on 5 of the runs, "
        'median solver time per step. Chains: `tests/systems.py`, natural low gain (I, 10) with nest="shrink" '
        "(lambda); the random plant: `random_plant(5, 1, 5)` with high (I, 0.1), low (0.1 I, 10).\n\n"
    )
    header = [
        "plant",
        "n",
        "solver",
        "sets v / o",
        "Minkowski facets / cells",
        "lambda",
        "design [s]",
        "M steps/s",
        "ns per step",
        "step latency [us]",
        "pivots mean / max",
        "pivot-limit steps",
        "MPC step [us]",
        "MPC solver",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['plant']} | {r['n']} | {r['solver']} | design failed: {r['error']} |" + " |" * (len(header) - 4))
            continue
        fc = f"{r['facets']} / {r['cells']}" if r["facets"] is not None else "-"
        lines.append(
            f"| {r['plant']} | {r['n']} | {r['solver']} | {r['sets']} | {fc} | {r['lambda']:.3g} | {r['design_s']:.1f} | "
            f"{r['steps_per_s'] / 1e6:.3f} | {1e9 / r['steps_per_s']:.0f} | {r['latency_us']:.0f} | "
            f"{r['pivots_mean']:.2f} / {r['pivots_max']} | {r['pivot_limit_steps']} | {r.get('mpc_step_us', float('nan')):.0f} | "
            f"{r.get('mpc_solver', '-')} |"
        )
    return head + "\n".join(lines) + "\n"


def to_markdown(rows, meta) -> str:
    batch_keys = [k for k in rows[0] if k.startswith("batch")]
    header = ["controller", "dtype", "devices"] + [f"{k} [M steps/s]" for k in batch_keys] + ["step latency median / max [us]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lat = f"{r['latency median_us']:.0f} / {r['latency max_us']:.0f}" if "latency median_us" in r else "-"
        cells = [r["controller"], r["dtype"], str(r["devices"])] + [f"{r[k] / 1e6:.2f}" for k in batch_keys] + [lat]
        lines.append("| " + " | ".join(cells) + " |")
    head = (
        f"# bench_ic: JAX controllers on the paper's example\n\n"
        f"Command: `{meta['command']}`  \nMachine: {meta['machine']['platform']}, {meta['machine']['cpus']} CPUs, "
        f"JAX {meta['machine']['jax']}  \nDate: {meta['machine']['date']}\n\n"
        "Controller-steps per second of `simulate_batch` (devices = 1) or `sweep` (batch sharded over "
        "host devices), 150-step closed loops of random sine/step/triangle references, median of repeated "
        "calls, compile excluded. The controller is an argument of the compiled loop (one compile serves "
        "every design of its sizes), except in the '(compiled in)' rows, where it is closed over "
        "(`jax.jit(lambda x0, r: icjax.simulate_batch(ctrl, x0, r))`: its numbers become constants). "
        "Latency: one jitted `icjax.step` called from Python, controller closed over.\n\n"
    )
    return head + "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--devices", type=int, default=None, help=argparse.SUPPRESS)  # child process
    ap.add_argument("--scaling-only", action="store_true", help="only the table of state sizes n = 2 .. 8")
    args = ap.parse_args(argv)
    if args.devices:
        print("CHILD " + json.dumps(measure(args.quick, sharded=True)))
        return
    meta = {"command": " ".join(["python", *sys.argv]), "machine": machine()}
    args.out.mkdir(parents=True, exist_ok=True)
    scale_rows = scaling(args.quick)
    scale_md = scaling_markdown(scale_rows)
    (args.out / "bench_scaling.json").write_text(json.dumps({"meta": meta, "rows": scale_rows}, indent=2))
    (args.out / "bench_scaling.md").write_text(
        f"# bench_ic: scaling\n\nCommand: `{meta['command']}`  \nMachine: "
        f"{meta['machine']['platform']}, {meta['machine']['cpus']} CPUs  \n"
        f"Date: {meta['machine']['date']}\n" + scale_md
    )
    print(scale_md)
    if args.scaling_only:
        return
    single = measure(args.quick, sharded=False)["rows"]
    cores = os.cpu_count() or 1
    multi = []
    if cores > 1:
        cmd = [sys.executable, __file__, "--devices", str(cores)] + (["--quick"] if args.quick else [])
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        multi = json.loads(res.stdout.split("CHILD ", 1)[1])["rows"]
    rows = single + multi
    (args.out / "bench_ic.json").write_text(json.dumps({"meta": meta, "rows": rows, "scaling": scale_rows}, indent=2))
    md = to_markdown(rows, meta) + scale_md
    (args.out / "bench_ic.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
