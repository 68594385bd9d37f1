"""Disturbed versions of Table I, Table II and the Monte Carlo study: nominal against robust designs.

    python experiments/disturbances.py --out results/disturbances [--runs 100000] [--mpc 100] [--quick]

Plants: the paper's example with ``W`` a box of +-0.05 in both states, and the 3-D plant of the
tests with a box of +-0.02 (small enough for non-empty robust sets). Controllers: IC, eIC (paper
example), the saturated LQR, each nominal (designed for ``W = 0``) and robust (designed with
``problem.W``: robust sets, the filter onto ``S_W(x)``), safe and not; MPC nominal and
constraint-tightened (``MPC(problem, tighten=True)``). Disturbances: uniform in ``W`` and
vertex-switching (``icjax.disturbances``).

Writes into ``--out``: ``table1.md`` (the paper's references from x0 = 0 under one disturbance
sequence of each kind), ``table2.md`` (time per step: MPC's solver under disturbance against the
nominal run, the JAX controllers' closed loops), ``disturbances.md`` (all tables, with the Monte
Carlo study: mean J, J / J_MPC, runs violating X or U; per plant and disturbance kind),
``results.json``, ``hist_J_*.png`` and ``sets.png`` (the nominal and robust sets of the example
with a disturbed trajectory).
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

import icjax  # noqa: E402
from icjax import plotting  # noqa: E402
from icjax.examples import random_plant, weights  # noqa: E402
from icjax.reporting import machine, markdown_table, save_figure  # noqa: E402

KINDS = {"uniform": icjax.disturbances.uniform, "vertex": icjax.disturbances.vertex}


def plants():
    paper = icjax.paper_problem()
    W = icjax.Polytope.box([-0.05, -0.05], [0.05, 0.05])
    yield (
        "paper example, W = +-0.05",
        paper,
        W,
        {
            "IC": lambda p, safe: icjax.design_ic(p, safe=safe),
            "eIC": lambda p, safe: icjax.design_eic(p, safe=safe),
            "LQR": lambda p, safe: icjax.design_lqr(p, safe=safe),
        },
        dict(N=150),
    )
    q = random_plant(3, 1, 1)
    hi, lo = weights(q)
    yield (
        "3-D plant, W = +-0.02",
        q,
        icjax.Polytope.box(-0.02 * np.ones(3), 0.02 * np.ones(3)),
        {
            "IC": lambda p, safe: icjax.design_ic(p, high=hi, low=lo, safe=safe),
            "LQR": lambda p, safe: icjax.design_lqr(p, law=hi, low=lo, safe=safe),
        },
        dict(N=60, direction=np.ones(3) / np.sqrt(3.0), amplitude=(0.5, 2.0), level=(-1.0, 1.0)),
    )


def controllers(problem, W, designs):
    out = {}
    for name, design in designs.items():
        for tag, p in (("nominal", problem), ("robust", problem.with_disturbance(W))):
            for safe in (False, True):
                out[f"{name} {tag}{' safe' if safe else ''}"] = design(p, safe=safe)
    return out


table = markdown_table


def disturbed_tables(problem, W, ctrls, mpcs, out):
    """Table I and II of the paper's example under one disturbance sequence of each kind."""
    n = problem.n
    refs = {name: f(150) for name, f in icjax.references.PAPER_REFERENCES.items()}
    rows, times = [], []
    for kind, make in KINDS.items():
        w = np.asarray(make(W)(jax.random.key(0), 150))
        for ref_name, r in refs.items():
            for name, c in {**ctrls, **mpcs}.items():
                tr = icjax.simulate(c, np.zeros(n), r, w=w)
                s = icjax.summarize(tr, r, problem)
                rows.append(
                    [
                        kind,
                        ref_name,
                        name,
                        float(s.cost),
                        float(max(s.violation_x, s.violation_u)),
                        int(s.infeasible + s.empty + s.qp_failed),
                    ]
                )
                if name.startswith("MPC") and ref_name == "sine":
                    st = np.asarray(tr.solve_time) * 1e3
                    times.append([name, kind, float(np.median(st)), float(st.max()), float(st.mean())])
    for name, c in mpcs.items():  # the nominal run (w = 0) for comparison
        st = np.asarray(c.simulate(np.zeros(n), refs["sine"]).solve_time) * 1e3
        times.append([name, "none (nominal run)", float(np.median(st)), float(st.max()), float(st.mean())])
    w = np.asarray(KINDS["vertex"](W)(jax.random.key(0), 150))
    for name in ("IC robust safe", "eIC robust safe", "LQR robust safe", "IC nominal"):
        c = ctrls[name]
        run = jax.jit(lambda x0, r, w, c=c: icjax.simulate(c, x0, r, w=w).x)
        run(np.zeros(n), refs["sine"], w).block_until_ready()
        t0 = time.perf_counter()
        for _ in range(100):
            run(np.zeros(n), refs["sine"], w).block_until_ready()
        times.append(
            [
                name + " (closed form, JAX, one jitted run)",
                "vertex",
                (time.perf_counter() - t0) / 100 / 150 * 1e3,
                float("nan"),
                float("nan"),
            ]
        )
    (out / "table1.md").write_text(
        "\n".join(table(["disturbance", "reference", "controller", "J", "max violation", "flagged steps"], rows)) + "\n"
    )
    (out / "table2.md").write_text(
        "\n".join(table(["controller", "disturbance", "median [ms]", "max [ms]", "mean [ms]"], times)) + "\n"
    )
    # the sets, nominal and robust, with one disturbed trajectory of the robust safe IC
    fig, ax = plt.subplots(figsize=(8, 5))
    plotting.plot_polytope(problem.X, ax, color="0.5", linestyle="--", alpha=0.0, label=r"$\mathcal{X}$")
    for c, tag, style in ((ctrls["IC nominal"], "nominal", "-"), (ctrls["IC robust"], "robust", ":")):
        plotting.plot_polytope(c.omega_low, ax, color="tab:blue", linestyle=style, label=rf"$\Omega^v$ {tag}")
        plotting.plot_polytope(c.omega_high, ax, color="tab:red", linestyle=style, label=rf"$\Omega^o$ {tag}")
    tr = icjax.simulate(ctrls["IC robust safe"], np.zeros(n), refs["sine"], w=w)
    ax.plot(np.asarray(tr.x)[:, 0], np.asarray(tr.x)[:, 1], "k", lw=1, label="IC robust safe, vertex-switching w")
    ax.set_xlabel(r"$x_1$")
    ax.set_ylabel(r"$x_2$")
    ax.set_title("Nominal and robust sets of the example, W = +-0.05")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small")
    save_figure(fig, out / "sets.png")
    return rows, times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/disturbances"))
    ap.add_argument("--runs", type=int, default=None, help="Monte Carlo runs per controller (default 10^5, quick 512)")
    ap.add_argument("--mpc", type=int, default=None, help="MPC runs, the first of the same runs (default 100, quick 4)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    runs = args.runs or (512 if args.quick else 100_000)
    n_mpc = args.mpc if args.mpc is not None else (4 if args.quick else 100)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    report = {"meta": {"command": " ".join(["python", *sys.argv]), "machine": machine(), "runs": runs, "mpc_runs": n_mpc}}
    md = [f"# Disturbances: nominal against robust designs ({runs} Monte Carlo runs per controller)", ""]
    for plant, problem, W, designs, family_kw in plants():
        if args.quick and not plant.startswith("paper"):
            continue
        PW = problem.with_disturbance(W)
        ctrls = controllers(problem, W, designs)
        mpcs = {"MPC nominal": icjax.MPC(PW), "MPC tightened": icjax.MPC(PW, tighten=True)}
        md += [f"## {plant}", ""]
        if plant.startswith("paper"):
            rows, times = disturbed_tables(problem, W, ctrls, mpcs, out)
            md += ["### Table I under disturbance: J of eq. (1), x0 = 0, one sequence per kind (key 0)", ""]
            md += table(["disturbance", "reference", "controller", "J", "max violation", "flagged steps"], rows) + [""]
            md += ["### Table II under disturbance: time per step [ms], sine reference", ""]
            md += table(["controller", "disturbance", "median", "max", "mean"], times) + [""]
            report["table1"], report["table2"] = rows, times
        domain = ctrls["IC robust"].domain
        rows, J = [], {}
        for kind, make in KINDS.items():
            family = icjax.references.paper_family(domain, disturbance=make(W), **family_kw)
            results = {name: icjax.monte_carlo(c, family, runs, key=7) for name, c in ctrls.items()}
            for name, c in mpcs.items():
                results[name] = icjax.monte_carlo(c, family, n_mpc, key=7)
            base = results["MPC tightened"].summary.cost
            for name, res in results.items():
                t = res.table()
                rows.append(
                    [
                        kind,
                        name,
                        t["runs"],
                        t["mean J"],
                        float(np.mean(res.summary.cost[:n_mpc] / base)),
                        t["runs violating X or U"],
                        t["runs with infeasible steps"],
                        t["runs with empty S(x)"],
                        t["runs with QP failures"],
                    ]
                )
                J[f"{kind}|{name}"] = res.summary.cost
        header = [
            "disturbance",
            "controller",
            "runs",
            "mean J",
            "J / J_MPC tightened",
            "runs violating X or U",
            "runs with infeasible steps",
            "runs with empty S(x)",
            "runs with QP failures",
        ]
        md += ["### Monte Carlo: starts in 0.98 robust Omega_v (a third at a vertex), references scaled into it", ""]
        md += table(header, rows) + [""]
        report[plant] = rows
        tag = "paper" if plant.startswith("paper") else "3d"
        fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
        for ax, kind in zip(axes, KINDS):
            costs = {k.split("|")[1]: v for k, v in J.items() if k.startswith(kind) and "MPC" not in k and "safe" in k}
            hi = np.percentile(np.concatenate(list(costs.values())), 99)
            plotting.plot_histograms(
                costs, ax, bins=np.linspace(0, hi, 60), title=f"{plant}: {kind} disturbances", fontsize="x-small"
            )
        axes[1].set_ylabel("")
        save_figure(fig, out / f"hist_J_{tag}.png")
    md += [
        "Nominal: designed for W = 0 (and its safe filter onto S(x) of the nominal set); robust: problem.W set "
        "(robust sets, the filter onto S_W(x)). Violating: a state outside X or an input outside U by more than "
        "1e-7. MPC tightened: constraints tightened by the disturbance tube (Chisci, Rossiter, Zappa 2001), "
        "recursively feasible with the shrinking horizon.",
        f"Total {time.perf_counter() - t_start:.0f} s.",
    ]
    (out / "disturbances.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps(report, indent=1, default=float))
    print("\n".join(md))


if __name__ == "__main__":
    main()
