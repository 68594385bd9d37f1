"""The MPC that never fails: the default ``icjax.MPC(problem)`` against quadprog's exact solve of the
condensed QP, on plants whose condensed QP is ill-conditioned, nominal and constraint-tightened.

    python experiments/mpc_formulations.py --out results/mpc [--runs 50] [--quick]

Plants: integrator chains of order 4, 5, 6 and 8 sampled at dt = 0.3 (``tests/systems.py``:
``|x_i| <= 5``, ``|u| <= 1``, ``Q = I``, ``R = 1``, the plants and weights of ``results/nesting``)
with horizons 150, 120, 90 and 60 over 150-step references; the paper's example (N = 150) and the
3-D plant of the tests (N = 60), each nominal and tightened under a box ``W`` (+-0.05, +-0.02) with
vertex-switching disturbances. ``--runs`` closed loops per plant from starts where quadprog's
MPC is feasible (``systems.mpc_runs``). Configurations on the same loops: the default, each
formulation with its default solver, ProxSuite on each form (the former default was ProxSuite on
the condensed form). Reports per configuration the steps flagged ``QP_FAILED``, the largest
``|J / J_quadprog - 1|`` and the median solve time per step. Writes ``formulations.md`` and
``formulations.json``.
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
from tqdm import tqdm  # noqa: E402

import icjax  # noqa: E402
from icjax.examples import integrator_chain, mpc_runs, random_plant  # noqa: E402
from icjax.mpc.controller import CONDENSED_MAX_CONDITION, CONDENSED_MAX_VARIABLES  # noqa: E402
from icjax.reporting import machine, markdown_table  # noqa: E402

#: name -> (MPC keyword arguments, at most this many of the runs: ProxSuite on the condensed form
#: spends up to 100 outer and 1500 inner iterations on every failing step, up to minutes each on
#: the 8-chain, so it runs on the first two runs with at most 100 inner iterations)
CONFIGS = {
    "default": ({}, None),
    "condensed (DAQP)": (dict(formulation="condensed"), None),
    "sparse (PIQP)": (dict(formulation="sparse"), None),
    "ProxSuite condensed": (dict(solver="proxsuite", formulation="condensed", solver_options=dict(max_iter_in=100)), 2),
    "ProxSuite sparse": (dict(solver="proxsuite", formulation="sparse"), None),
}


def plants(quick: bool):
    """``(name, problem, M, W half-width or None)``."""
    for order, N in ((4, 150),) if quick else ((4, 150), (5, 120), (6, 90), (8, 60)):
        p = integrator_chain(order, dt=0.3)
        yield f"chain {order}, dt 0.3, N {N}", p.with_horizon(N), 150, None
    yield "paper example, N 150", icjax.paper_problem(), 150, None
    if quick:
        return
    yield "paper example, N 150, tightened (W +-0.05)", icjax.paper_problem(), 150, 0.05
    q = random_plant(3, 1, 1).with_horizon(60)
    yield "3-D plant, N 60", q, 60, None
    yield "3-D plant, N 60, tightened (W +-0.02)", q, 60, 0.02


def costs(traj, refs, problem) -> np.ndarray:
    e = traj.x - refs
    return np.einsum("bki,ij,bkj->b", e, problem.Q, e) + np.einsum("bki,ij,bkj->b", traj.u, problem.R, traj.u)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/mpc"))
    ap.add_argument("--runs", type=int, default=None, help="closed loops per plant (default 50, quick 2)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--resume", action="store_true", help="keep the plants already in formulations.json")
    args = ap.parse_args(argv)
    runs = args.runs or (2 if args.quick else 50)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"meta": {"command": " ".join(["python", *sys.argv]), "machine": machine(), "runs": runs}}
    rows = []
    saved = args.out / "formulations.json"
    if args.resume and saved.exists():  # an interrupted run: its finished plants stay as they are
        old = json.loads(saved.read_text())
        if old["meta"]["runs"] == runs:
            report.update({k: v for k, v in old.items() if k != "meta"})
            rows = old["meta"].get("rows", [])
    todo = list(plants(args.quick))
    for name, problem, M, half in tqdm(todo, desc="plants", unit="plant"):
        if name in report:
            continue
        tighten = half is not None
        if tighten:
            problem = problem.with_disturbance(icjax.Polytope.box(-half * np.ones(problem.n), half * np.ones(problem.n)))
        ref_mpc = icjax.MPC(problem, solver="quadprog", formulation="condensed", tighten=tighten)
        x0s, refs = mpc_runs(problem, runs, M, seed=11, mpc=ref_mpc)
        w = None
        if tighten:
            w = np.random.default_rng(3).choice([-1.0, 1.0], size=(runs, M, problem.n)) * half
        t0 = time.perf_counter()
        ref = ref_mpc.simulate_batch(x0s, refs, w=w)
        J0 = costs(ref, refs, problem)
        entry = {
            "quadprog condensed": {
                "failed_steps": int(ref.qp_failed.sum()),
                "median_ms": float(np.median(ref.solve_time) * 1e3),
                "seconds": time.perf_counter() - t0,
            }
        }
        for cname, (kw, cap) in CONFIGS.items():
            mpc = icjax.MPC(problem, tighten=tighten, **kw)
            t0 = time.perf_counter()
            sel = slice(0, cap)
            tr = mpc.simulate_batch(x0s[sel], refs[sel], w=None if w is None else w[sel])
            rel = np.abs(costs(tr, refs[sel], problem) - J0[sel]) / J0[sel]
            viol = float(np.max(problem.X.F @ tr.x.reshape(-1, problem.n).T - problem.X.g[:, None]))
            entry[cname] = {
                "solver": mpc.solver,
                "formulation": mpc.formulation,
                "choice": mpc.choice,
                "failed_steps": int(tr.qp_failed.sum()),
                "runs_with_failures": int(np.sum(tr.qp_failed.any(axis=1))),
                "max_rel_J": float(rel.max()),
                "median_ms": float(np.median(tr.solve_time) * 1e3),
                "max_violation_X": viol,
                "seconds": time.perf_counter() - t0,
            }
            label = cname if cap is None or cap >= runs else f"{cname} (first {cap} runs)"
            rows.append(
                [
                    name,
                    label,
                    f"{mpc.solver}, {mpc.formulation}",
                    entry[cname]["failed_steps"],
                    entry[cname]["runs_with_failures"],
                    f"{rel.max():.1e}",
                    f"{entry[cname]['median_ms']:.3f}",
                    f"{entry['quadprog condensed']['median_ms']:.3f}",
                    f"{max(viol, 0.0):.1e}",
                ]
            )
        report[name] = entry
        write(args.out, runs, rows, report)
    print((args.out / "formulations.md").read_text())


def write(out: Path, runs: int, rows, report):
    order = [name for name, *_ in plants(False)]  # a resumed run appends: the table keeps the plants' order
    rows = sorted(rows, key=lambda row: order.index(row[0]) if row[0] in order else len(order))
    header = [
        "plant",
        "configuration",
        "solver, formulation",
        "steps QP_FAILED",
        "runs with failures",
        "max |J / J_quadprog - 1|",
        "median step [ms]",
        "quadprog step [ms]",
        "max violation of X",
    ]
    md = [
        f"# MPC formulations: {runs} closed loops per plant against quadprog's exact condensed solve",
        "",
        f"`{report['meta']['command']}`, {report['meta']['machine']['date']}, {report['meta']['machine']['platform']}, "
        f"{report['meta']['machine']['cpus']} CPUs (shared: times are indicative, compare within a row).",
        "",
        *markdown_table(header, rows, str),
    ]
    md += [
        "",
        "Same starts, references (and disturbances) for every configuration; quadprog (Goldfarb-Idnani, exact) on "
        "the condensed QP is the reference and failed no step. `default` is `icjax.MPC(problem)`: DAQP on the condensed "
        f"form while cond(H) <= {CONDENSED_MAX_CONDITION:.0e} (and N m <= {CONDENSED_MAX_VARIABLES} with a shrinking "
        "horizon), else PIQP on the sparse form.",
    ]
    (out / "formulations.md").write_text("\n".join(md) + "\n")
    report["meta"]["rows"] = rows
    (out / "formulations.json").write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
