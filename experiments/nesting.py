"""What the nesting remedies cost in J: ``nest="shrink"`` against ``low="auto"``.

    python experiments/nesting.py --out results/nesting [--runs 10000] [--mpc 50] [--quick]

Plants: integrator chains of order 3, 4 and 5 (``tests/systems.py``: ``|x_i| <= 5``, ``|u| <= 1``,
``Q = I``, ``R = 1``, natural low-gain weights ``(I, 10)``, which do not nest) and the 3-D plant
of the tests (its low gain nests: the remedies should cost nothing). For each: lambda* (how far
``Omega_o`` must shrink to fit), IC with ``nest="shrink"`` on the natural weights, IC with
``low="auto"``, their safe variants, the safe saturated LQR, and MPC on a subset; Monte Carlo J
on the same runs (references along the first state, scaled into the intersection of the two
``Omega_v``, starts inside it). Writes ``nesting.md`` and ``nesting.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64
import numpy as np  # noqa: E402

import icjax  # noqa: E402
from icjax.examples import integrator_chain, random_plant, weights  # noqa: E402
from icjax.reporting import machine, markdown_table  # noqa: E402


def plants(quick: bool):
    for order in (3,) if quick else (3, 4, 5):
        p = integrator_chain(order)
        yield f"integrator chain, order {order}", p, (p.Q, p.R), (np.eye(order), 10.0 * np.eye(1))
    if not quick:
        q = random_plant(3, 1, 1)
        hi, lo = weights(q)
        yield "3-D plant of the tests", q, hi, lo


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/nesting"))
    ap.add_argument("--runs", type=int, default=None, help="Monte Carlo runs (default 10^4, quick 256)")
    ap.add_argument("--mpc", type=int, default=None, help="MPC runs (default 50, quick 2)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    runs = args.runs or (256 if args.quick else 10_000)
    n_mpc = args.mpc if args.mpc is not None else (2 if args.quick else 50)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, report = [], {"meta": {"command": " ".join(["python", *sys.argv]), "machine": machine(), "runs": runs}}
    for plant, problem, high, low in plants(args.quick):
        t0 = time.perf_counter()
        try:
            designs = {
                "IC shrink": icjax.design_ic(problem, high=high, low=low),
                "IC auto": icjax.design_ic(problem, high=high, low="auto"),
            }
        except ValueError as err:  # e.g. the closed form's vertex enumeration at high order
            rows.append([plant, "-", "-", f"design failed: {err}"[:160]] + ["-"] * 5)
            report[plant] = {"error": str(err)}
            continue
        auto_low = designs["IC auto"].weights["low"]
        designs["IC shrink safe"] = icjax.design_ic(problem, high=high, low=low, safe=True)
        designs["IC auto safe"] = icjax.design_ic(problem, high=high, low=auto_low, safe=True)
        designs["LQR safe"] = icjax.design_lqr(problem, law=high, low=low, safe=True)
        lam = float(designs["IC shrink"].scales[1])
        both = icjax.Polytope(
            np.vstack([designs["IC shrink"].domain.F, designs["IC auto"].domain.F]),
            np.concatenate([designs["IC shrink"].domain.g, designs["IC auto"].domain.g]),
        )
        family = icjax.references.paper_family(
            both, N=2 * problem.horizon, starts="inside", amplitude=(0.5, 4.0), level=(-2.0, 2.0)
        )
        res = {k: icjax.monte_carlo(c, family, runs, key=11, progress=False) for k, c in designs.items()}
        mpc = icjax.MPC(problem)
        res["MPC"] = icjax.monte_carlo(mpc, family, n_mpc, key=11, progress=False)
        entry_solver = f"{mpc.solver}, {mpc.formulation}"
        base = res["MPC"].summary.cost
        entry = {"lambda*": lam, "auto low": [np.asarray(a).tolist() for a in auto_low], "MPC solver": entry_solver}
        for name, r in res.items():
            t = r.table()
            entry[name] = {**t, "J / J_MPC": float(np.mean(r.summary.cost[:n_mpc] / base))}
            rows.append(
                [
                    plant,
                    name if name != "MPC" else f"MPC ({entry_solver})",
                    f"{lam:.3g}" if name.startswith("IC shrink") else "-",
                    f"Qv {np.diag(auto_low[0]).round(4).tolist()}, Rv {float(auto_low[1][0, 0]):g}"
                    if name.startswith("IC auto")
                    else "-",
                    f"{t['mean J']:.4g}",
                    f"{entry[name]['J / J_MPC']:.4g}",
                    t["runs violating X or U"],
                    t["runs with infeasible steps"],
                    f"{time.perf_counter() - t0:.0f}",
                ]
            )
        report[plant] = entry
    header = [
        "plant",
        "controller",
        "lambda* (shrink)",
        "low weights (auto)",
        "mean J",
        "J / J_MPC",
        "runs violating X or U",
        "runs with infeasible steps",
        "seconds so far",
    ]
    md = [
        f"# Nesting remedies: J over {runs} runs (MPC: first {n_mpc})",
        "",
        *markdown_table(header, rows, str),
    ]
    md += [
        "",
        "shrink: the natural low-gain weights (I, 10 R) with Omega_o scaled by lambda* to fit into Omega_v; "
        "auto: the low-gain weights of the grid (sigma Q, rho R) with the largest nested Omega_v. Runs: "
        "references along the first state scaled into both domains, starts inside them. MPC: `icjax.MPC(problem)` "
        "(its default solver and formulation, named in the table).",
    ]
    (args.out / "nesting.md").write_text("\n".join(md) + "\n")
    (args.out / "nesting.json").write_text(json.dumps(report, indent=1, default=float))
    print("\n".join(md))


if __name__ == "__main__":
    main()
