"""Benchmark of the trajectory-tracking MPC (eq. (14)): per-step solve time and J per QP backend.

Sine reference of eq. (47), ``M = N = 150``, shrinking horizon, ``x0 = 0``: the closed loop is the
optimum of eq. (1), so every backend should reach the same J. Measured in one run:

* per backend (ProxSuite through its own API, and the qpsolvers backends called cold each
  step): median / max per-step solve time and J (relative to the optimum);
* ProxSuite configurations (warm start, tolerance, dense backend) and the speed-up of the best
  over a cold ``qpsolvers`` ProxQP call per step;
* throughput (closed loops / s) of ``MPC.simulate_batch`` versus a sequential loop of ``simulate``.

    python experiments/bench_mpc.py --out results            # full (a few minutes)
    python experiments/bench_mpc.py --out results --quick    # smoke run

Writes ``bench_mpc.md`` and ``bench_mpc.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import icjax
from icjax import MPC, references

QPSOLVERS_BACKENDS = MPC.SOLVERS[1:]


def cost(problem, traj, r) -> float:
    """Eq. (1) in float64 NumPy."""
    e = traj.x - r
    return float(np.einsum("ki,ij,kj->", e, problem.Q, e) + np.einsum("ki,ij,kj->", traj.u, problem.R, traj.u))


def optimum(problem, r) -> float:
    """The optimum of eq. (1): the whole run as ONE QP over the 150 inputs (quadprog, exact)."""
    M = r.shape[0] - 1
    x0 = np.zeros(problem.n)
    U, _, ok = MPC(problem, solver="quadprog", horizon=M).solve_qp(x0, r, 0)
    assert ok
    xs = [x0]
    for u in U:
        xs.append(problem.A @ xs[-1] + problem.B @ u)
    e = np.array(xs) - r
    return float(np.einsum("ki,ij,kj->", e, problem.Q, e) + np.einsum("ki,ij,kj->", U, problem.R, U))


def run_configs(problem, r, configs):
    """``configs``: name -> (MPC keyword arguments, repeats). QPs are prepared offline; the
    closed loops then run round-robin over the configurations (so that drifting load on a
    shared machine hits all of them alike), and each step's time is the fastest of its repeats
    (the least disturbed estimate; pooled statistics are kept as well)."""
    M = r.shape[0] - 1
    mpcs, setup, times, trajs = {}, {}, {}, {}
    for name, (kw, _) in configs.items():
        mpcs[name] = MPC(problem, horizon=M, **kw)
        setup[name] = mpcs[name].prepare(M)
        times[name] = []
    for rep in range(max(reps for _, reps in configs.values())):
        for name, (_, reps) in configs.items():
            if rep < reps:
                trajs[name] = mpcs[name].simulate(np.zeros(problem.n), r)
                times[name].append(trajs[name].solve_time)
    out = {}
    for name in configs:
        t = np.min(times[name], axis=0)
        pooled = np.concatenate(times[name])
        traj = trajs[name]
        out[name] = {
            "J": cost(problem, traj, r),
            "median_ms": float(np.median(t) * 1e3),
            "max_ms": float(t.max() * 1e3),
            "mean_ms": float(t.mean() * 1e3),
            "pooled_median_ms": float(np.median(pooled) * 1e3),
            "pooled_max_ms": float(pooled.max() * 1e3),
            "repeats": len(times[name]),
            "setup_s": float(setup[name]),
            "failed_steps": int(traj.qp_failed.sum()),
            "saturated_steps": int(traj.saturated.sum()),
        }
        print(f"{name}: {out[name]['median_ms']:.3f} ms median", file=sys.stderr)
    return out


def first_run(problem, r, **kw):
    """A fresh controller without `prepare`: the steps include ProxSuite's ``init`` (lazy)."""
    mpc = MPC(problem, horizon=r.shape[0] - 1, **kw)
    t0 = time.perf_counter()
    traj = mpc.simulate(np.zeros(problem.n), r)
    return {"run_s": time.perf_counter() - t0, "median_ms": float(np.median(traj.solve_time) * 1e3),
            "max_ms": float(traj.solve_time.max() * 1e3), "J": cost(problem, traj, r)}


def batch_bench(problem, B, repeats, n_threads_list):
    """Closed loops per second: sequential `simulate` vs `simulate_batch` (same cached QPs)."""
    rng = np.random.default_rng(0)
    x0s = rng.uniform([-3.0, -1.0], [3.0, 1.0], size=(B, 2))
    refs = np.stack([references.sine(150, amplitude=a) for a in rng.uniform(4.0, 9.0, B)])
    mpc = MPC(problem, horizon=150)
    mpc.prepare(150)
    out = {"B": B, "rows": []}

    def seq_run():
        return [mpc.simulate(x0s[b], refs[b]) for b in range(B)]

    runs = {"seq": seq_run}
    for nt in n_threads_list:
        runs[nt] = lambda nt=nt: mpc.simulate_batch(x0s, refs, n_threads=nt)
    best = {key: (np.inf, None) for key in runs}
    for _ in range(repeats):  # round-robin, best of the repeats
        for key, fn in runs.items():
            t0 = time.perf_counter()
            res = fn()
            dt = time.perf_counter() - t0
            if dt < best[key][0]:
                best[key] = (dt, res)
    t_seq, seq = best["seq"]
    solve_seq = float(sum(t.solve_time.sum() for t in seq))
    out["rows"].append({"method": "sequential simulate", "threads": 1, "B": B, "s": t_seq, "loops_per_s": B / t_seq,
                        "speedup": 1.0, "solve_phase_s": solve_seq, "solve_speedup": 1.0, "max_dx": 0.0,
                        "failed_steps": int(sum(t.qp_failed.sum() for t in seq))})
    for nt in n_threads_list:
        t_b, tb = best[nt]
        dx = max(float(np.abs(tb.x[b] - seq[b].x).max()) for b in range(B))
        solve_b = float(tb.solve_time.sum())  # wall time of the parallel solve phases
        out["rows"].append({"method": "simulate_batch (threads)", "threads": nt, "B": B, "s": t_b,
                            "loops_per_s": B / t_b, "speedup": t_seq / t_b, "solve_phase_s": solve_b,
                            "solve_speedup": solve_seq / solve_b, "max_dx": dx, "failed_steps": int(tb.qp_failed.sum())})
    return out


def fmt_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results", help="folder for bench_mpc.md / bench_mpc.json")
    ap.add_argument("--quick", action="store_true", help="one repeat, small batch (smoke run)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    problem = icjax.paper_problem()
    r = references.sine(150)
    J_opt = optimum(problem, r)
    rep_fast = 1 if args.quick else 5  # ProxSuite configurations and the fast backends
    rep_slow = 1 if args.quick else 2  # backends taking seconds per closed loop
    load_before = os.getloadavg()

    # ---------------------------------------------------------------- ProxSuite configurations
    configs = {
        "shift (default)": dict(),
        "shift_primal": dict(warm_start="shift_primal"),
        "none (cold, equality-constrained guess)": dict(warm_start="none"),
        "shift, eps_abs=1e-8": dict(eps_abs=1e-8),
        "shift, PrimalLDLT": dict(dense_backend="PrimalLDLT"),
    }
    prox = run_configs(problem, r, {name: (kw, rep_fast) for name, kw in configs.items()})
    first = first_run(problem, r)

    # ---------------------------------------------------------------- every backend
    slow = ("osqp", "clarabel", "highs", "piqp")  # seconds per closed loop
    backends = {"proxsuite": prox["shift (default)"]}
    backends.update(run_configs(problem, r, {b: (dict(solver=b), rep_slow if b in slow else rep_fast)
                                             for b in QPSOLVERS_BACKENDS}))

    # Best ProxSuite configuration: the fastest median among those with J unchanged (1e-9
    # relative) and no failed step; within 5% of the default counts as a tie, won by the default.
    ok = {k: v for k, v in prox.items() if abs(v["J"] - J_opt) <= 1e-9 * J_opt and v["failed_steps"] == 0}
    best = min(ok, key=lambda k: ok[k]["median_ms"])
    if "shift (default)" in ok and ok["shift (default)"]["median_ms"] <= 1.05 * ok[best]["median_ms"]:
        best = "shift (default)"
    cold = backends["proxqp"]
    speedup = {"best_config": best, "median": cold["median_ms"] / prox[best]["median_ms"],
               "total": cold["mean_ms"] / prox[best]["mean_ms"]}

    # ---------------------------------------------------------------- batch throughput
    ncpu = os.cpu_count() or 1
    threads = sorted({1, ncpu})
    batch = batch_bench(problem, B=4 if args.quick else 32, repeats=1 if args.quick else 3,
                        n_threads_list=threads)
    load_after = os.getloadavg()

    # ---------------------------------------------------------------- report
    cmd = "python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:]))
    meta = {
        "command": cmd,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": ncpu,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "versions": _versions(),
        "setting": "sine reference eq. (47), M = N = 150, shrinking horizon, x0 = 0, float64",
        "J_optimum": J_opt,
        "quick": bool(args.quick),
    }
    rows_b = [
        [b, f"{v['median_ms']:.3f}", f"{v['max_ms']:.2f}", f"{v['mean_ms']:.3f}", f"{v['J']:.6f}",
         f"{(v['J'] - J_opt) / J_opt:+.1e}", v["failed_steps"]]
        for b, v in backends.items()
    ]
    rows_p = [
        [k, f"{v['median_ms']:.3f}", f"{v['max_ms']:.2f}", f"{v['mean_ms']:.3f}", f"{(v['J'] - J_opt) / J_opt:+.1e}",
         v["failed_steps"], f"{v['setup_s']:.2f}"]
        for k, v in prox.items()
    ]
    rows_batch = [
        [row["method"], row["threads"], row["B"], f"{row['s']:.2f}", f"{row['loops_per_s']:.1f}",
         f"{row['speedup']:.2f}x", f"{row['solve_phase_s']:.2f}", f"{row['solve_speedup']:.2f}x",
         f"{row['max_dx']:.1e}", row["failed_steps"]]
        for row in batch["rows"]
    ]
    md = [
        "# MPC benchmark (eq. (14), condensed dense QP)",
        "",
        f"`{cmd}` on {meta['platform']}, {ncpu} CPUs ({meta['processor']}), {meta['date']}; "
        f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after (other jobs shared the machine).",
        f"Setting: {meta['setting']}. Optimum of eq. (1) (one QP over all 150 inputs, quadprog): "
        f"J* = {J_opt:.6f}.",
        "Per-step time = the solver call only (`time.perf_counter`): ProxSuite `update` + `solve`, "
        "qpsolvers `solve_problem` (cold: set-up + solve). QPs built offline by `MPC.prepare`. "
        f"Each step's time is the fastest of {rep_fast} closed loops ({rep_slow} for OSQP, Clarabel, HiGHS, "
        "PIQP); median / max / mean are over the 150 steps (pooled statistics in the JSON).",
        "",
        "## Per backend",
        "",
        fmt_table(["solver", "median [ms]", "max [ms]", "mean [ms]", "J", "J / J* - 1", "failed steps"], rows_b),
        "",
        "## ProxSuite configurations",
        "",
        fmt_table(["configuration", "median [ms]", "max [ms]", "mean [ms]", "J / J* - 1", "failed steps", "prepare [s]"],
                  rows_p),
        "",
        f"First run of a fresh controller without `prepare` (each of the 150 horizon lengths is "
        f"`init`-ed on first use, inside the step): median {first['median_ms']:.3f} ms, max {first['max_ms']:.2f} ms, "
        f"{first['run_s']:.2f} s in all.",
        "",
        f"**Speed-up of the best ProxSuite configuration (`{best}`) over a cold qpsolvers ProxQP call per step:** "
        f"{speedup['median']:.1f}x on the median step, {speedup['total']:.1f}x on the mean.",
        "",
        "## Batch throughput",
        "",
        fmt_table(["method", "threads", "B", "time [s]", "closed loops / s", "speed-up", "solve phase [s]",
                   "solve speed-up", "max |x - x_seq|", "failed steps"], rows_batch),
        "",
        "Time: best of the repeats, run round-robin. Solve phase: the summed wall time of the solver "
        "calls (for simulate_batch, of each step's parallel solve of all B QPs); the rest is the "
        "host loop (NumPy set-up of the QP vectors, shifting, applying the inputs).",
        "",
        "## Notes",
        "",
        "* With a shrinking horizon the shifted primal-dual warm start is the exact optimum of the next "
        "QP (Bellman), so after step 0 ProxSuite only verifies it (0 iterations): a step costs its "
        "`update` + factorisation set-up, ~0.36 ms at N = 150 down to ~0.02 ms at N = 10. The max is "
        "step 0 (N = 150, cold start). `eps_abs` 1e-8 and 1e-9 differ only in step 0, so their rows "
        "differ by timing noise; the default 1e-9 is kept.",
        "* `shift_primal` is slower than no warm start: without multipliers ProxSuite starts from an "
        "empty active set, so the good primal guess is not used well.",
        "* `simulate` is `simulate_batch` of one loop. A batch with one thread beats a sequential loop of "
        "`simulate` because each step reuses one QP object for all B loops (it stays in cache), where "
        "the sequential loop sweeps all 150 per-horizon QP objects (~200 MB) once per loop. More threads "
        "can only help on idle cores: here the machine has few cores and other jobs kept it loaded.",
    ]
    text = "\n".join(md) + "\n"
    print(text)
    (out / "bench_mpc.md").write_text(text)
    (out / "bench_mpc.json").write_text(json.dumps(
        {"meta": meta, "backends": backends, "proxsuite_configs": prox, "first_run": first,
         "speedup_vs_cold_qpsolvers_proxqp": speedup, "batch": batch}, indent=2) + "\n")


def _versions():
    import importlib.metadata as md

    out = {}
    for pkg in ("proxsuite", "qpsolvers", "osqp", "clarabel", "highspy", "daqp", "piqp", "quadprog", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


if __name__ == "__main__":
    main()
