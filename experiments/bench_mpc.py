"""Benchmark of the trajectory-tracking MPC (eq. (14)): per-step solve time against the horizon,
for both formulations and the fastest backends, in disturbed closed loops.

Measured in one run, on the same closed loops (same ``x0``, reference and disturbance sequence for
every configuration; their states agree to the solvers' tolerance, reported):

* **horizon sweep**: a double integrator sampled at 0.01 s (position +-2, speed +-5, acceleration
  +-5; the Crazyflie's axis, ``icjax.quadrotor.axis_problems``), a 0.25 Hz sine on the position,
  vertex-switching acceleration gusts of +-1 m/s^2, a receding horizon of ``N`` steps
  (``shrinking=False``, the reference held past its end) for ``N`` in {50, 100, 200, 400, 800}:
  per-step solve time (median, p95, max) of the default ``icjax.MPC(problem)``, ProxSuite on the
  condensed and on the sparse form, DAQP (condensed), quadprog (condensed, through qpsolvers)
  and PIQP (sparse); J relative to quadprog's;
* **paper example**: eq. (44)-(45), ``N = 150`` receding, the sine of eq. (47) over 150 steps,
  vertex-switching ``w`` of +-0.05, the same configurations;
* **batch throughput** of ``MPC.simulate_batch`` against a loop of ``simulate`` (paper example).

* **the default's rule** (``--rule``, issue 31): the whole step (``MPC.simulate``'s wall time per
  step: vectors, warm start, solve, applied input) of the default and of every backend but
  quadprog at ``N`` in {50, 100, 200, 400, 800} on three problems: the double integrator's axis
  above, the rate model's lateral axis (``quadrotor.vehicle_problems(model="rate")``) and both
  rate axes as one QP (``n = 6``, ``m = 2``); a backend over 10x the fastest of its formulation
  is not run at the problem's longer horizons.

    python experiments/bench_mpc.py --out results            # full (several minutes)
    python experiments/bench_mpc.py --out results --quick    # smoke run
    python experiments/bench_mpc.py --out results --rule     # the default's rule (~6 min)

Writes ``bench_mpc.md``, ``bench_mpc.json`` and ``bench_mpc.png`` into ``--out`` (``--rule``:
``bench_mpc_rule.md`` and ``.json``).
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

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import icjax  # noqa: E402
import icjax.quadrotor  # noqa: E402,F401
from icjax import MPC, references  # noqa: E402

#: name -> MPC keyword arguments; the reference of J is quadprog's exact condensed solve
CONFIGS = {
    "default (auto)": {},
    "ProxSuite condensed": dict(solver="proxsuite", formulation="condensed"),
    "ProxSuite sparse": dict(solver="proxsuite", formulation="sparse"),
    "DAQP condensed": dict(solver="daqp", formulation="condensed"),
    "quadprog condensed": dict(solver="quadprog", formulation="condensed"),
    "PIQP sparse": dict(solver="piqp", formulation="sparse"),
}
REFERENCE = "quadprog condensed"


def cost(problem, traj, r) -> float:
    """Eq. (1) in float64 NumPy."""
    e = traj.x - r
    return float(np.einsum("ki,ij,kj->", e, problem.Q, e) + np.einsum("ki,ij,kj->", traj.u, problem.R, traj.u))


def vertex_switching(rng, M: int, corner) -> np.ndarray:
    """``w_k`` at a random vertex of the box ``[-corner, corner]`` each step."""
    return rng.choice([-1.0, 1.0], size=(M, len(corner))) * np.asarray(corner)


def axis_problem(N: int) -> icjax.TrackingProblem:
    """The lateral Crazyflie axis at 100 Hz with the weights of the MPC issue, horizon ``N``."""
    A, B = icjax.quadrotor.double_integrator(0.01)
    return icjax.TrackingProblem(
        A,
        B,
        icjax.Polytope.box([-2.0, -5.0], [2.0, 5.0]),
        icjax.Polytope.box([-5.0], [5.0]),
        np.diag([1.0, 0.05]),
        np.array([[2e-3]]),
        horizon=N,
    )


def axis_loop(M: int, rng):
    """``(x0, reference, w)``: a 1.6 m, 0.25 Hz sine (position and speed), gusts of +-1 m/s^2."""
    t = np.arange(M + 1) * 0.01
    om = 2 * np.pi * 0.25
    r = np.stack([1.6 * np.sin(om * t), 1.6 * om * np.cos(om * t)], axis=1)
    dt = 0.01
    return np.zeros(2), r, vertex_switching(rng, M, [0.5 * dt * dt * 1.0, dt * 1.0])


def run_configs(problem, x0, r, w, configs, repeats: int):
    """Each configuration's disturbed closed loop with a receding horizon: QPs prepared offline, the
    loops run round-robin (drifting load hits all alike), each step's time the fastest of its
    repeats. Returns name -> statistics (and the trajectory, for J and the state deviation)."""
    M = r.shape[0] - 1
    mpcs, setup, times, trajs = {}, {}, {}, {}
    for name, kw in configs.items():
        mpcs[name] = MPC(problem, shrinking=False, **kw)
        setup[name] = mpcs[name].prepare(M)
        times[name] = []
    for _ in range(repeats):
        for name in configs:
            trajs[name] = mpcs[name].simulate(x0, r, w=w)
            times[name].append(trajs[name].solve_time)
    out = {}
    ref = trajs.get(REFERENCE)
    for name in configs:
        t = np.min(times[name], axis=0)
        traj = trajs[name]
        J = cost(problem, traj, r)
        out[name] = {
            "solver": mpcs[name].solver,
            "formulation": mpcs[name].formulation,
            "choice": mpcs[name].choice,
            "J": J,
            "median_ms": float(np.median(t) * 1e3),
            "p95_ms": float(np.percentile(t, 95) * 1e3),
            "max_ms": float(t.max() * 1e3),
            "mean_ms": float(t.mean() * 1e3),
            "setup_s": float(setup[name]),
            "failed_steps": int(traj.qp_failed.sum()),
            "steps": M,
            "repeats": repeats,
            "max_dx_vs_reference": None if ref is None else float(np.abs(traj.x - ref.x).max()),
        }
        print(f"  {name}: {out[name]['median_ms']:.3f} ms median, J {J:.8g}", file=sys.stderr, flush=True)
    if ref is not None:
        J0 = cost(problem, ref, r)
        for v in out.values():
            v["J_rel_vs_reference"] = (v["J"] - J0) / J0
    return out


#: the problems of the default's rule, each with its closed loop (issue 31): name -> (problem at
#: horizon N, the loop's (x0, reference, w) for M steps)
def rate_axis_problem(N: int) -> icjax.TrackingProblem:
    """The rate model's lateral axis (``(p, v, a)``, the input the change of the commanded
    acceleration), horizon ``N`` (`icjax.quadrotor.vehicle_problems`)."""
    return icjax.quadrotor.vehicle_problems(N, model="rate")[0]


def two_axis_problem(N: int) -> icjax.TrackingProblem:
    """Both axes of the rate model as one QP (``n = 6``, ``m = 2``: the block-diagonal problem
    that `icjax.decoupled` splits)."""
    import scipy.linalg

    lat, ver = icjax.quadrotor.vehicle_problems(N, model="rate")
    bd = scipy.linalg.block_diag
    return icjax.TrackingProblem(
        bd(lat.A, ver.A),
        bd(lat.B, ver.B),
        icjax.Polytope.product([lat.X, ver.X]),
        icjax.Polytope.product([lat.U, ver.U]),
        bd(lat.Q, ver.Q),
        bd(lat.R, ver.R),
        horizon=N,
        tail=lat.tail,
    )


def sine_pva(M: int, amplitude: float, phase: float = 0.0) -> np.ndarray:
    """``(p, v, a)`` of a 0.25 Hz sine of ``amplitude`` at 0.01 s."""
    t = np.arange(M + 1) * 0.01
    om = 2 * np.pi * 0.25
    arg = om * t + phase
    return np.stack([amplitude * np.sin(arg), amplitude * om * np.cos(arg), -amplitude * om**2 * np.sin(arg)], axis=1)


def rate_loop(M: int, rng, axes=("lateral",)):
    """``(x0, reference, w)`` on the rate model: per axis a 0.25 Hz sine (1.5 m lateral, 1.0 m
    vertical, a quarter period apart; within the workspace and the commands' box), vertex-
    switching disturbances on ``(p, v)`` at the model's half-widths (`RATE_HALF_WIDTHS`)."""
    refs, corners = [], []
    for axis in axes:
        refs.append(sine_pva(M, 1.5 if axis == "lateral" else 1.0, 0.0 if axis == "lateral" else np.pi / 2))
        corners.append(np.r_[icjax.quadrotor.RATE_HALF_WIDTHS[axis], 0.0])
    r = np.concatenate(refs, axis=1)
    return np.zeros(r.shape[1]), r, vertex_switching(rng, M, np.concatenate(corners))


#: the rule's problems: name -> (problem of N, loop of M steps)
RULE_PROBLEMS = {
    "double integrator": (axis_problem, lambda M: axis_loop(M, np.random.default_rng(0))),
    "rate axis": (rate_axis_problem, lambda M: rate_loop(M, np.random.default_rng(2))),
    "two-axis rate": (two_axis_problem, lambda M: rate_loop(M, np.random.default_rng(3), ("lateral", "vertical"))),
}
#: the backends the rule chooses from, on the whole step (vectors, warm start, solve, applied input)
RULE_CONFIGS = {name: kw for name, kw in CONFIGS.items() if name != "quadprog condensed"}
#: a configuration this many times the fastest of its own formulation at one horizon is not
#: run at the longer ones of that problem (ProxSuite's sparse form took 0.4 s a step on the
#: two-axis QP at N = 100, 140x PIQP's)
DROP_OVER = 10.0


def whole_steps(problem, x0, r, w, configs, repeats: int):
    """Per configuration: the closed loop's wall time per step (``simulate`` over ``M``, the QPs
    and workspaces prepared before), the best of ``repeats`` round-robin runs; J and failures."""
    M = r.shape[0] - 1
    mpcs = {name: MPC(problem, shrinking=False, **kw) for name, kw in configs.items()}
    setup = {name: mpc.prepare(M) for name, mpc in mpcs.items()}
    best, trajs = {name: np.inf for name in configs}, {}
    for _ in range(repeats):
        for name, mpc in mpcs.items():
            t0 = time.perf_counter()
            trajs[name] = mpc.simulate(x0, r, w=w)
            best[name] = min(best[name], (time.perf_counter() - t0) / M)
    out = {}
    for name, mpc in mpcs.items():
        tr = trajs[name]
        out[name] = {
            "solver": mpc.solver,
            "formulation": mpc.formulation,
            "choice": mpc.choice,
            "step_ms": float(best[name] * 1e3),
            "solve_median_ms": float(np.median(tr.solve_time) * 1e3),
            "setup_s": float(setup[name]),
            "J": cost(problem, tr, r),
            "failed_steps": int(tr.qp_failed.sum()),
        }
    exact = [v["J"] for v in out.values() if v["failed_steps"] == 0]
    for v in out.values():
        v["J_rel_vs_best"] = (v["J"] - min(exact)) / min(exact) if exact else None
    return out


def rule_sweep(horizons, M: int, repeats: int):
    """`whole_steps` of every `RULE_CONFIGS` on every `RULE_PROBLEMS` at every horizon."""
    rows = {}
    for pname, (make, loop) in RULE_PROBLEMS.items():
        x0, r, w = loop(M)
        dropped = set()  # over DROP_OVER x the fastest at a shorter horizon: not run at longer ones
        for N in horizons:
            print(f"{pname}, N = {N}", file=sys.stderr, flush=True)
            configs = {name: kw for name, kw in RULE_CONFIGS.items() if name not in dropped}
            stats = whole_steps(make(N), x0, r, w, configs, repeats)
            exact = [v for v in stats.values() if v["failed_steps"] == 0]
            fastest = min((v["step_ms"] for v in exact), default=np.nan)
            for name, v in stats.items():
                v["over_fastest"] = v["step_ms"] / fastest
                # against the fastest of its own form: the same growth in N (the sparse forms'
                # cost is about linear, the condensed ones' faster), so it stays behind
                own = min((u["step_ms"] for u in exact if u["formulation"] == v["formulation"]), default=np.inf)
                if v["step_ms"] > DROP_OVER * own and not name.startswith("default"):
                    dropped.add(name)
                print(
                    f"  {name}: {v['step_ms']:.3f} ms/step ({v['over_fastest']:.2f}x), J {v['J']:.10g}",
                    file=sys.stderr,
                    flush=True,
                )
            rows[f"{pname}|{N}"] = stats
    return rows


def horizon_sweep(horizons, M: int, repeats: int):
    rng = np.random.default_rng(0)
    x0, r, w = axis_loop(M, rng)
    rows = {}
    for N in horizons:
        print(f"N = {N}", file=sys.stderr, flush=True)
        rows[N] = run_configs(axis_problem(N), x0, r, w, CONFIGS, repeats)
    return rows


def paper_disturbed(repeats: int):
    p = icjax.paper_problem()
    rng = np.random.default_rng(1)
    r = references.sine(150)
    w = vertex_switching(rng, 150, [0.05, 0.05])
    print("paper example", file=sys.stderr, flush=True)
    return run_configs(p, np.zeros(2), r, w, CONFIGS, repeats)


def batch_bench(B: int, repeats: int):
    """Closed loops per second: sequential `simulate` vs `simulate_batch` (default MPC, cached QPs)."""
    problem = icjax.paper_problem()
    rng = np.random.default_rng(0)
    x0s = rng.uniform([-3.0, -1.0], [3.0, 1.0], size=(B, 2))
    refs = np.stack([references.sine(150, amplitude=a) for a in rng.uniform(4.0, 9.0, B)])
    mpc = MPC(problem)
    mpc.prepare(150)
    best = {"sequential simulate": np.inf, "simulate_batch": np.inf}
    for _ in range(repeats):
        t0 = time.perf_counter()
        seq = [mpc.simulate(x0s[b], refs[b]) for b in range(B)]
        best["sequential simulate"] = min(best["sequential simulate"], time.perf_counter() - t0)
        t0 = time.perf_counter()
        bat = mpc.simulate_batch(x0s, refs)
        best["simulate_batch"] = min(best["simulate_batch"], time.perf_counter() - t0)
    dx = max(float(np.abs(bat.x[b] - seq[b].x).max()) for b in range(B))
    return {
        "B": B,
        "solver": mpc.solver,
        "formulation": mpc.formulation,
        "max_dx": dx,
        "rows": [{"method": k, "s": v, "loops_per_s": B / v} for k, v in best.items()],
    }


def fmt_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def config_rows(stats: dict, lead=()):
    fastest = min(v["median_ms"] for v in stats.values() if v["failed_steps"] == 0)
    rows = []
    for name, v in stats.items():
        rel = v.get("J_rel_vs_reference")
        rows.append(
            [
                *lead,
                name,
                f"{v['solver']}, {v['formulation']}",
                f"{v['median_ms']:.3f}",
                f"{v['p95_ms']:.3f}",
                f"{v['max_ms']:.2f}",
                f"{v['median_ms'] / fastest:.2f}",
                "-" if rel is None else f"{rel:+.1e}",
                f"{v['max_dx_vs_reference']:.1e}" if v["max_dx_vs_reference"] is not None else "-",
                v["failed_steps"],
            ]
        )
    return rows


def figure(sweep: dict, path: Path):
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    horizons = sorted(sweep)
    for name in CONFIGS:
        med = np.array([sweep[N][name]["median_ms"] for N in horizons])
        p95 = np.array([sweep[N][name]["p95_ms"] for N in horizons])
        mx = np.array([sweep[N][name]["max_ms"] for N in horizons])
        default = name.startswith("default")
        line = ax.plot(
            horizons, med, "k--" if default else "o-", label=name, lw=2.0 if default else 1.2, zorder=3 if default else 2
        )[0]
        ax.fill_between(horizons, med, p95, color=line.get_color(), alpha=0.15)
        ax.plot(horizons, mx, ":", color=line.get_color(), lw=0.8)
    ax.axhline(10.0, color="k", lw=0.8, ls="--")
    ax.text(horizons[0], 11.5, "10 ms: the period at 100 Hz", fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(horizons, [str(N) for N in horizons])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("horizon N (steps of 0.01 s)")
    ax.set_ylabel("solve time per step [ms]")
    ax.set_title("MPC per step, disturbed closed loop (double integrator): median (line), p95 (band), max (dotted)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results", help="folder for bench_mpc.md/.json/.png")
    ap.add_argument("--quick", action="store_true", help="two horizons, short loops, one repeat (smoke run)")
    ap.add_argument("--steps", type=int, default=None, help="closed-loop steps of the sweep (default 200)")
    ap.add_argument("--figure-only", action="store_true", help="redraw bench_mpc.png from bench_mpc.json")
    ap.add_argument(
        "--rule",
        action="store_true",
        help="only the default's rule: the whole step on its three problems (bench_mpc_rule.md/.json)",
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.rule:
        return rule_main(out, args, argv)
    if args.figure_only:
        saved = json.loads((out / "bench_mpc.json").read_text())["sweep"]
        figure({int(N): v for N, v in saved.items()}, out / "bench_mpc.png")
        return
    horizons, steps, repeats = _sizes(args)
    load_before = os.getloadavg()
    sweep = horizon_sweep(horizons, steps, repeats)
    paper = paper_disturbed(1 if args.quick else 3)
    batch = batch_bench(4 if args.quick else 16, 1 if args.quick else 3)
    meta = _meta(argv, load_before, quick=bool(args.quick), sweep_steps=steps, repeats=repeats)
    cmd, load_after = meta["command"], meta["loadavg_after"]
    header = [
        "N",
        "configuration",
        "solver, form",
        "median [ms]",
        "p95 [ms]",
        "max [ms]",
        "median / fastest",
        "J vs quadprog",
        "max |x - x_quadprog|",
        "failed steps",
    ]
    sweep_rows = [row for N in horizons for row in config_rows(sweep[N], (N,))]
    ratio = {
        N: sweep[N]["default (auto)"]["median_ms"] / min(v["median_ms"] for v in sweep[N].values() if v["failed_steps"] == 0)
        for N in horizons
    }
    md = [
        "# MPC benchmark: per-step solve time against the horizon (eq. (14))",
        "",
        f"`{cmd}` on {meta['platform']}, {meta['cpu_count']} CPUs ({meta['processor']}), {meta['date']}; load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (a shared machine: compare rows of one run, as ratios).",
        "",
        "Per-step time = the solver call only (`time.perf_counter` around the backend's update + solve), QPs and "
        f"workspaces built offline by `MPC.prepare`; each step's time is the fastest of {repeats} closed loops run "
        "round-robin. Every configuration runs the same closed loop (same x0, reference, disturbances); "
        "`max |x - x_quadprog|` shows the states agree to the solvers' tolerance. J relative to quadprog's exact "
        "solve on the condensed form.",
        "",
        f"## Horizon sweep: double integrator at 0.01 s, receding horizon, {steps} steps, gusts of +-1 m/s^2",
        "",
        fmt_table(header, sweep_rows),
        "",
        "Default against the fastest configuration without failures (median): "
        + ", ".join(f"N = {N}: {ratio[N]:.2f}x" for N in horizons)
        + ".",
        "",
        "![per-step time against N](bench_mpc.png)",
        "",
        "## Paper example, N = 150 receding, vertex-switching w of +-0.05, 150 steps",
        "",
        fmt_table(header[1:], config_rows(paper)),
        "",
        f"## Batch throughput (paper example, default MPC = {batch['solver']} on the {batch['formulation']} form, "
        f"B = {batch['B']})",
        "",
        fmt_table(
            ["method", "time [s]", "closed loops / s"],
            [[row["method"], f"{row['s']:.2f}", f"{row['loops_per_s']:.1f}"] for row in batch["rows"]],
        ),
        "",
        f"max |x_batch - x_sequential| = {batch['max_dx']:.1e}.",
    ]
    text = "\n".join(md) + "\n"
    print(text)
    (out / "bench_mpc.md").write_text(text)
    (out / "bench_mpc.json").write_text(
        json.dumps(
            {
                "meta": meta,
                "sweep": {str(N): v for N, v in sweep.items()},
                "paper": paper,
                "batch": batch,
                "default_over_fastest": ratio,
            },
            indent=2,
            default=float,
        )
        + "\n"
    )
    figure(sweep, out / "bench_mpc.png")


def rule_main(out: Path, args, argv):
    """The default's rule (`icjax.MPC`'s ``solver="auto"``, ``formulation="auto"``) against every
    backend on the whole step: the table of the rule's docstring."""
    horizons, steps, repeats = _sizes(args)
    load_before = os.getloadavg()
    rows = rule_sweep(horizons, steps, repeats)
    meta = _meta(argv, load_before, steps=steps, repeats=repeats)
    cmd, load_after = meta["command"], meta["loadavg_after"]
    names = list(RULE_CONFIGS)
    table = []
    for key, stats in rows.items():
        pname, N = key.split("|")
        d = stats["default (auto)"]
        cells = [
            "-"
            if n not in stats
            else f"{stats[n]['step_ms']:.3f}" + ("" if stats[n]["failed_steps"] == 0 else f" ({stats[n]['failed_steps']} failed)")
            for n in names[1:]
        ]
        spread = max((abs(v["J_rel_vs_best"]) for v in stats.values() if v["failed_steps"] == 0), default=np.nan)
        picks = f"{d['solver']}, {d['formulation']}" + ("" if d["failed_steps"] == 0 else f" ({d['failed_steps']} failed)")
        table.append([pname, N, picks, *cells, f"**{d['over_fastest']:.2f}**", f"{spread:.1e}"])
    worst = max(stats["default (auto)"]["over_fastest"] for stats in rows.values())
    md = [
        "# The default MPC against every backend: the whole step (eq. (14), receding horizon)",
        "",
        f"`{cmd}` on {meta['platform']}, {meta['cpu_count']} CPUs, {meta['date']}; load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (a shared machine: compare rows of one run, as ratios).",
        "",
        f"Time per step = `MPC.simulate`'s wall time over its {steps} steps (the QP's vectors, the warm start, "
        f"the solve, the applied input; the QPs and workspaces built before by `MPC.prepare`), the best of "
        f"{repeats} closed loops run round-robin; ms. Problems: the double integrator's axis (`axis_problem`, "
        "a 1.6 m sine, gusts of 1 m/s^2), the rate model's lateral axis (`vehicle_problems(model='rate')`, a "
        "1.5 m sine in (p, v, a), vertex-switching w at its half-widths) and both rate axes as one QP (n = 6, "
        "m = 2; 1.0 m vertical sine a quarter period later). J spread: the largest |J - J_best| / J_best over "
        "the configurations without a failed step. A dash: not run, over "
        f"{DROP_OVER:.0f}x the fastest of its formulation at a shorter horizon of that problem. Where the "
        "default is the same configuration as a column, its ratio to that column is the run-to-run noise.",
        "",
        fmt_table(["problem", "N", "default picks", *[f"{n} [ms]" for n in names[1:]], "default / fastest", "J spread"], table),
        "",
        f"The default is at most {worst:.2f}x the fastest backend run, on every row.",
    ]
    text = "\n".join(md) + "\n"
    print(text)
    (out / "bench_mpc_rule.md").write_text(text)
    (out / "bench_mpc_rule.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2, default=float) + "\n")


def _sizes(args):
    """``(horizons, steps, repeats)`` of a run (``--quick``: two horizons, short loops, once)."""
    horizons = (50, 100) if args.quick else (50, 100, 200, 400, 800)
    return horizons, args.steps or (20 if args.quick else 200), 1 if args.quick else 2


def _meta(argv, load_before, **extra) -> dict:
    """The run's command, date, machine, load and the solvers' versions."""
    return {
        "command": "python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "versions": _versions(),
        **extra,
    }


def _versions():
    import importlib.metadata as md

    out = {}
    for pkg in ("proxsuite", "qpsolvers", "daqp", "piqp", "quadprog", "numpy", "scipy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


if __name__ == "__main__":
    main()
