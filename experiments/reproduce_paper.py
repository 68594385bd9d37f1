"""Reproduce the paper's experiments: Table I, Table II, Figures 3-5 (and more) in one command.

    python experiments/reproduce_paper.py --out results/paper [--quick]

Writes into ``--out``: ``design.json`` and ``sets.png`` (the invariant sets), ``table1.md/.csv``
(J and % versus MPC per reference, the paper's values beside), ``table2.md/.csv`` (time of
repeated simulations of the sine per controller and solver, longest step), ``fig3_sine.png``,
``fig4_step.png``, ``fig5_triangle.png`` (first state), ``signals_<ref>.png`` (``c_k``,
``u_k``), ``state_plane_<ref>.png``, and ``results.json`` with everything. Each file is
written as soon as its numbers exist, so an interrupted run keeps what it finished.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import icjax  # noqa: E402
from icjax import plotting  # noqa: E402
from icjax.reporting import Results, machine, save_figure, step_latency, write_table  # noqa: E402

PAPER_TABLE1 = {  # Table I of the paper: J of MPC, IC, eIC
    "sine": {"MPC": 313.0, "IC": 313.0, "eIC": 342.0},
    "step": {"MPC": 118.0, "IC": 137.0, "eIC": 150.0},
    "triangle": {"MPC": 291.0, "IC": 313.0, "eIC": 347.0},
}
PAPER_TABLE2 = {  # Table II (GUROBI block): total [s] of 100 simulations, longest step [ms]
    "MPC (GUROBI)": (126.0, 17.0),
    "IC (GUROBI LP)": (31.0, 5.0),
    "eIC (GUROBI LP)": (104.0, 15.0),
}
#: MPC solvers of Table II: the default first (its percentages are the base), then each backend
MPC_BACKENDS = ["auto", "proxsuite", "daqp", "piqp", "quadprog", "osqp", "clarabel", "highs"]


def design(problem):
    """The paper's controllers (eq. (46)) and their safe variants."""
    ctrls = {
        "IC": icjax.design_ic(problem),
        "eIC": icjax.design_eic(problem),
        "LQR (saturated)": icjax.design_lqr(problem),
        "IC safe": icjax.design_ic(problem, safe=True),
        "eIC safe": icjax.design_eic(problem, safe=True),
        "LQR safe": icjax.design_lqr(problem, safe=True),
    }
    return ctrls


def design_summary(ctrls) -> dict:
    eic = ctrls["eIC"]
    names = {"low": "Omega_v (low gain)", "mid": "Omega_s (eIC middle)", "high": "Omega_o (high gain)"}
    sets = {
        names[name]: {"facets": S.n_facets, "iterations": int(st.iterations)}
        for name, S, st in zip(eic.SET_NAMES, eic.sets, eic.structure.sets)
    }
    return {
        "sets": dict(sorted(sets.items(), key=lambda kv: kv[1]["facets"])),
        "IC pair (Omega_v + Omega_o)": {"facets": ctrls["IC"].pair.n_facets, "cells": ctrls["IC"].pair.n_cells},
        "eIC pairs": {"v+s facets": eic.pair_low_mid.n_facets, "s+o facets": eic.pair_mid_high.n_facets},
    }


def table1(problem, ctrls, mpc, refs, out, results):
    header = [
        "reference",
        "controller",
        "J",
        "% vs MPC",
        "paper J",
        "paper %",
        "max violation",
        "infeasible",
        "saturated",
        "filtered",
    ]
    rows, trajs = [], {}
    for ref_name, r in tqdm(refs.items(), desc="Table I", unit="reference"):
        runs = {}
        if mpc is not None:
            runs["MPC"] = mpc.simulate(np.zeros(problem.n), r)
        for name, c in ctrls.items():
            runs[name] = icjax.simulate(c, np.zeros(problem.n), r)
        trajs[ref_name] = runs
        summaries = {k: icjax.summarize(t, r, problem) for k, t in runs.items()}
        J = {k: float(s.cost) for k, s in summaries.items()}
        base = J.get("MPC")
        for name, s in summaries.items():
            paper = PAPER_TABLE1[ref_name].get(name.split(" ")[0] if name in ("IC", "eIC", "MPC") else "", None)
            pct = (J[name] / base - 1) * 100 if base else float("nan")
            paper_pct = (paper / PAPER_TABLE1[ref_name]["MPC"] - 1) * 100 if paper and name != "MPC" else None
            rows.append(
                [
                    ref_name,
                    name,
                    round(J[name], 2),
                    "-" if name == "MPC" else f"{pct:+.1f}%",
                    "-" if paper is None else paper,
                    "-" if paper_pct is None else f"{paper_pct:+.0f}%",
                    float(max(s.violation_x, s.violation_u)) if max(s.violation_x, s.violation_u) > 1e-12 else 0,
                    int(s.infeasible + s.empty + s.qp_failed),
                    int(s.saturated),
                    int(s.filtered),
                ]
            )
        write_table(
            out,
            "table1",
            header,
            rows,
            "Table I: tracking cost J of eq. (1), x0 = 0, M = N = 150",
            "MPC: `icjax.MPC(problem)` (DAQP on the condensed QP), horizon 150, shrinking (the full OCP optimum). Max violation: the largest "
            "violation of X or U over the run (0: none above 1e-12). Infeasible: steps where the interpolation LP "
            "had no solution and the low-gain fallback was used (or S(x) was empty, or a QP failed). "
            "Saturated: steps where the law's input was clipped onto U. Filtered: steps where the "
            "safety filter changed the input.",
        )
        results.put("table1", rows)
    return trajs


def figures(problem, ctrls, trajs, refs, out):
    eic = ctrls["eIC"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    plotting.plot_sets(eic, ax, X=problem.X)
    ax.set_title("Invariant sets of the example (eq. (46))")
    save_figure(fig, out / "sets.png")
    numbers = {"sine": 3, "step": 4, "triangle": 5}
    shown = ["MPC", "IC", "eIC", "LQR (saturated)", "IC safe"]
    for ref_name, runs in trajs.items():
        r = refs[ref_name]
        sel = {k: runs[k].x for k in shown if k in runs}
        fig, ax = plt.subplots(figsize=(7, 3.5))
        plotting.plot_tracking(r, sel, ax, title=f"Fig. {numbers[ref_name]}: first state, {ref_name} reference")
        save_figure(fig, out / f"fig{numbers[ref_name]}_{ref_name}.png")
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        plotting.plot_signals({"IC c": runs["IC"].c, "eIC c": runs["eIC"].c}, a1, ylabel=r"$c_k$")
        plotting.plot_signals({k: runs[k].u for k in shown if k in runs}, a2, ylabel=r"$u_k$")
        a1.set_title(f"Interpolation coefficients and inputs, {ref_name} reference")
        save_figure(fig, out / f"signals_{ref_name}.png")
        fig, ax = plt.subplots(figsize=(8, 4.5))
        plotting.plot_state_plane(eic, sel, ax, X=problem.X, reference=r)
        ax.set_title(f"State plane, {ref_name} reference")
        save_figure(fig, out / f"state_plane_{ref_name}.png")


def _time_runs(run, repeats: int, budget_s: float):
    """Time up to ``repeats`` runs, stopping early once ``budget_s`` is spent (slow backends).

    Returns ``(runs timed, total seconds, longest step seen in solve_time)``.
    """
    longest, done, t0 = 0.0, 0, time.perf_counter()
    while done < repeats and (done == 0 or time.perf_counter() - t0 < budget_s):
        tr = run()
        done += 1
        if tr.solve_time is not None:
            longest = max(longest, float(np.max(tr.solve_time)))
    return done, time.perf_counter() - t0, longest


def _solver_label(problem, solver: str) -> str:
    """``"daqp, condensed (default)"`` for ``solver="auto"``, else the solver and its formulation."""
    mpc = icjax.MPC(problem, solver=solver)
    return f"{mpc.solver}, {mpc.formulation}" + (" (default)" if solver == "auto" else "")


def table2(problem, ctrls, refs, out, results, repeats: int, backends: list, budget_s: float):
    r = refs["sine"]
    x0 = np.zeros(problem.n)
    header = [
        "controller",
        "solver",
        "runs timed",
        f"t for {repeats} runs [s]",
        "t_max [ms]",
        "% t vs MPC (default)",
        "% t_max",
    ]
    jobs = [("MPC", _solver_label(problem, b), b) for b in backends]
    for name in ("IC", "eIC"):
        jobs.append((name, "closed form (JAX)", name))
        jobs.append((name, "HiGHS LP per step", name))
    for name in ("IC safe", "eIC safe", "LQR (saturated)", "LQR safe"):
        jobs.append((name, "closed form (JAX)", name))
    raw = []
    for ctrl_name, solver, spec in tqdm(jobs, desc="Table II", unit="config"):
        if ctrl_name == "MPC":
            mpc = icjax.MPC(problem, solver=spec)
            mpc.prepare(len(r) - 1)  # build the QPs of every horizon length (design, not timed)
            done, total, longest = _time_runs(lambda mpc=mpc: mpc.simulate(x0, r), repeats, budget_s)
        elif solver.startswith("HiGHS"):
            c = ctrls[spec]
            lp = icjax.LPController(c)
            done, total, longest = _time_runs(lambda lp=lp: icjax.simulate(lp, x0, r), repeats, budget_s)
        else:
            c = ctrls[spec]
            run = jax.jit(lambda x0, r, c=c: icjax.simulate(c, x0, r).x)
            run(x0, r).block_until_ready()  # compile (not timed)
            t0 = time.perf_counter()
            for _ in range(repeats):
                run(x0, r).block_until_ready()
            done, total = repeats, time.perf_counter() - t0
            longest = float(step_latency(c, r).max())
        raw.append((ctrl_name, solver, done, total * repeats / done, longest))
        ref = next((t for t in raw if t[0] == "MPC" and t[1].endswith("(default)")), None)

        def pct(value, base):
            return f"{(value / base - 1) * 100:+.1f}%"

        rows = [
            [c_, s_, d_, round(t_, 4), round(l_ * 1e3, 3)]
            + (["-", "-"] if ref is None or (c_, s_) == ref[:2] else [pct(t_, ref[3]), pct(l_, ref[4])])
            for c_, s_, d_, t_, l_ in raw
        ]
        paper = "; ".join(f"{k}: {v[0]:.0f} s, {v[1]:.0f} ms" for k, v in PAPER_TABLE2.items())
        write_table(
            out,
            "table2",
            header,
            rows,
            f"Table II: time of {repeats} closed-loop simulations of the sine reference (M = N = 150)",
            "Design (LQR, sets, QP matrices) not timed, as in the paper. Closed form: one jitted call "
            "per simulation (150 steps inside); its t_max is the longest latency of one jitted step "
            "called from Python (dispatch included). HiGHS / MPC: host loops, t_max the longest step. "
            f"Entries slower than {budget_s:.0f} s in all were timed on fewer runs ('runs timed') and "
            f"scaled to {repeats}. Paper (MATLAB + YALMIP, i7-4790, GUROBI block): {paper}.",
        )
        results.put("table2", rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/paper"))
    ap.add_argument("--quick", action="store_true", help="a short run for CI: few repeats, the default MPC only")
    ap.add_argument("--repeats", type=int, default=None, help="simulations per Table II entry (default 100, quick 3)")
    ap.add_argument("--budget", type=float, default=None, help="seconds per Table II entry before it stops early (default 20)")
    args = ap.parse_args(argv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    repeats = args.repeats or (3 if args.quick else 100)
    backends = ["auto"] if args.quick else MPC_BACKENDS
    results = Results(out, {"command": " ".join(["python", *sys.argv]), "machine": machine(), "quick": args.quick})
    t_start = time.perf_counter()

    problem = icjax.paper_problem()
    t0 = time.perf_counter()
    ctrls = design(problem)
    summary = design_summary(ctrls)
    summary["design_seconds"] = time.perf_counter() - t0
    (out / "design.json").write_text(json.dumps(summary, indent=2))
    results.put("design", summary)
    refs = {name: f(150) for name, f in icjax.references.PAPER_REFERENCES.items()}
    mpc = icjax.MPC(problem)
    trajs = table1(problem, ctrls, mpc, refs, out, results)
    figures(problem, ctrls, trajs, refs, out)
    table2(problem, ctrls, refs, out, results, repeats, backends, args.budget or (5.0 if args.quick else 20.0))
    results.put("total_seconds", time.perf_counter() - t_start)
    print((out / "table1.md").read_text())
    print((out / "table2.md").read_text())
    print(f"wrote {out}/ in {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
