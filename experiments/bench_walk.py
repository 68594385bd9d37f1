"""The facet walk against the closed form's full scan and the active set, at the vehicle's size:
the rate model's robust safe IC and eIC (`icjax.quadrotor.designs`), both axes (issue 28, part 3).

    python experiments/bench_walk.py --out results/facet_walk [--samples 10000] [--vehicle-runs 10000]

Per kind, axis and pair, on ``--samples`` random ``(x, r)`` (states around and beyond
``Omega_v``, references inside it; `icjax.examples.states_and_references`): whether the walk
(`icjax.pairs.facet_walk.walk_pair`, cold: no last facet) decides feasibility as the scan does,
``max |c_walk - c_scan|`` where feasible, the share certified (the rest would take the fallback
``c = 1``), its moves (mean, 99th percentile, max) and the facets it evaluates (the start set,
then each move's neighbours); then the batched solves per second of one jitted, vmapped
`icjax.interpolate` at batch 4096 for the three solve kinds, measured alternately in one run.
With ``--vehicle-runs``: the robust safe IC by the walk flown on that many runs of the vehicle
study's waypoint family around the nonlinear cascade (`vehicle`). Writes ``bench_walk.md`` and
``bench_walk.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import icjax  # noqa: E402
from icjax import quadrotor  # noqa: E402
from icjax.examples import states_and_references  # noqa: E402
from icjax.pairs.closed_form import solve_pair  # noqa: E402
from icjax.pairs.facet_walk import walk_pair  # noqa: E402
from icjax.reporting import machine, markdown_table  # noqa: E402

BATCH = 4096
SOLVERS = ("closed_form", "facet_walk", "active_set")


def rates(fs: dict, x, r, rounds: int = 3, seconds: float = 1.0) -> dict:
    """Solves per second of each jitted, batched ``fs[name]`` on the first `BATCH` samples: the
    best of ``rounds`` rounds that run every solver in turn (drifting load hits all alike), each
    round the median of its calls over ``seconds``."""
    xb, rb = jnp.asarray(x[:BATCH]), jnp.asarray(r[:BATCH])
    for f in fs.values():
        jax.block_until_ready(f(xb, rb))
    best = {name: 0.0 for name in fs}
    for _ in range(rounds):
        for name, f in fs.items():
            times, end = [], time.perf_counter() + seconds
            while time.perf_counter() < end or len(times) < 3:
                t0 = time.perf_counter()
                jax.block_until_ready(f(xb, rb))
                times.append(time.perf_counter() - t0)
            best[name] = max(best[name], len(xb) / float(np.median(times)))
    return best


def study(kind: str, count: int) -> list:
    designs = {s: quadrotor.designs(N=100, kinds=(kind,), solver=s)[kind] for s in SOLVERS}
    rows = []
    for axis in ("lateral", "vertical"):
        ctrl = {s: getattr(d, axis) for s, d in designs.items()}
        x, r = states_and_references(ctrl["closed_form"].omega_low.vertices(), count, seed=21 if axis == "lateral" else 22)
        speed = rates({s: jax.jit(jax.vmap(lambda x, r, c=c: icjax.interpolate(c, x, r).c)) for s, c in ctrl.items()}, x, r)
        fw = ctrl["facet_walk"]
        for level, walk in enumerate(fw.pairs):
            outer, inner = fw.sets[level], fw.sets[level + 1]

            def both(x, r, walk=walk, outer=outer, inner=inner, level=level):
                po = jnp.zeros_like(x) if level == 0 else r
                cold = -jnp.ones((), jnp.int32)  # no last facet
                return walk_pair(walk, outer, po, inner, r, x, cold), solve_pair(walk.pair, x, po, r)

            w, scan = jax.jit(jax.vmap(both))(jnp.asarray(x), jnp.asarray(r))
            c, feasible, certified, moves, evals = (np.asarray(v) for v in (w.c, w.feasible, w.certified, w.moves, w.evaluations))
            ok = np.asarray(scan.feasible)
            degree = np.sum(np.asarray(walk.neighbours) >= 0, axis=1)
            rows.append(
                {
                    "kind": kind,
                    "axis": axis,
                    "pair": level,
                    "facets": walk.pair.n_facets,
                    "degree_mean": float(degree.mean()),
                    "degree_max": int(degree.max()),
                    "start_facets": int(np.unique(np.asarray(walk.start)).size),
                    "samples": count,
                    "feasible": int(ok.sum()),
                    "feasibility_disagreements": int(np.sum(feasible != ok)),
                    "certified_of_feasible": int(np.sum(certified & ok)),
                    "max_c_error": float(np.max(np.abs(c - np.asarray(scan.c))[ok], initial=0.0)),
                    "moves_mean": float(moves[ok].mean()),
                    "moves_p99": float(np.percentile(moves[ok], 99)),
                    "moves_max": int(moves.max()),
                    "evaluations_mean": float(evals[ok].mean()),
                    "evaluations_p99": float(np.percentile(evals[ok], 99)),
                    "evaluations_max": int(evals.max()),
                    "max_evaluations": int(walk.max_evaluations),
                    "solves_per_s": speed,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


#: the vehicle study's family (``experiments/crazyflie.py``: 5 waypoints up to 5 cm from the
#: walls, 3 m/s, 2 m/s^2, at rest 0.5 s before and 1 s after, gusts up to 1 m/s^2)
FAMILY = dict(M=800, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0), margin=0.05)


def vehicle(runs: int, seed: int = 0) -> dict:
    """The robust safe IC by the walk on the nonlinear cascade (the rate model's loop): ``runs``
    of the study's family (`icjax.monte_carlo`, with `quadrotor.vehicle_statistics`): runs that
    leave X or U, steps that took the fallback (``MAX_PIVOTS``), the premise (mismatch inside W)."""
    ic = quadrotor.designs(800, kinds=("ic",), solver="facet_walk")["ic"]
    plant, output = quadrotor.loop_of("rate")
    family = quadrotor.rate_family(icjax.references.waypoint_family(**FAMILY))
    t0 = time.perf_counter()
    res = icjax.monte_carlo(
        ic.controller, family, runs, key=seed, plant=plant, output=output, summaries=quadrotor.vehicle_statistics()
    )
    ext, summary = res.extra, res.summary
    return {
        "runs": runs,
        "seconds": time.perf_counter() - t0,
        "runs_violating_X_or_U": int(np.sum(summary.violating())),
        "steps_with_fallback": int(np.sum(np.asarray(summary.max_pivots))),
        "runs_with_fallback": int(np.sum(np.asarray(summary.max_pivots) > 0)),
        "runs_with_e_outside_W": int(np.sum(ext["W"][:, 0] > 0)),
        "most_moves_in_a_step": int(np.max(ext["pivots"])),
        "mean_J": float(np.mean(np.asarray(summary.cost))),
        "scenarios": scenarios(ic.controller, plant, output),
    }


def scenarios(ctrl, plant, output) -> dict:
    """The authors' step and the figure-eight (with the study's gusts, key 5) on the nonlinear
    cascade from hover, as ``experiments/crazyflie.py`` flies them: the steps that took the
    walk's fallback (``MAX_PIVOTS``), the violations of X and U, J."""
    model, M = quadrotor.design_model("rate"), FAMILY["M"]
    cases = {
        "step": (icjax.references.crazyflie_step(M, 0.01), None),
        "figure-eight": (icjax.references.figure_eight(M, 0.01), np.asarray(quadrotor.gusts(jax.random.key(5), M))),
    }
    x0 = np.asarray(model.state(quadrotor.hover_state()))
    out = {}
    for name, (r, w) in cases.items():
        r = np.asarray(model.reference(r))
        tr = icjax.simulate(ctrl, x0, r, w=w, plant=plant, output=output)
        s = icjax.summarize(tr, r, ctrl)
        out[name] = {
            "fallback_steps": int(np.sum((np.asarray(tr.status) & int(icjax.Status.MAX_PIVOTS)) != 0)),
            "violation_x": float(s.violation_x),
            "violation_u": float(s.violation_u),
            "J": float(s.cost),
        }
    return out


def to_markdown(rows, meta, argv, fleet=None) -> str:
    header = ["kind", "axis", "pair", "facets", "degree mean / max", "start facets", "feasible of samples"]
    header += ["disagree", "certified", "max abs c err", "moves mean / p99 / max", "ratios evaluated mean / p99 / max (cap)"]
    header += [f"{s} [solves/s]" for s in SOLVERS]
    table = [
        [
            row["kind"],
            row["axis"],
            row["pair"],
            row["facets"],
            f"{row['degree_mean']:.1f} / {row['degree_max']}",
            row["start_facets"],
        ]
        + [f"{row['feasible']} / {row['samples']}", row["feasibility_disagreements"], row["certified_of_feasible"]]
        + [f"{row['max_c_error']:.1e}", f"{row['moves_mean']:.1f} / {row['moves_p99']:.0f} / {row['moves_max']}"]
        + [f"{row['evaluations_mean']:.0f} / {row['evaluations_p99']:.0f} / {row['evaluations_max']} ({row['max_evaluations']})"]
        + [f"{row['solves_per_s'][s]:.3g}" for s in SOLVERS]
        for row in rows
    ]
    return "\n".join(
        [
            "# The facet walk at the vehicle's size (rate model, robust safe IC and eIC)",
            "",
            f"`python experiments/bench_walk.py {' '.join(argv)}`; {meta['platform']}, {meta['cpus']} CPUs, "
            f"JAX {meta['jax']}, {meta['date']}.",
            "",
            *markdown_table(header, table, fmt=str),
            "",
            "*disagree*: samples where the walk and the full scan decide feasibility differently; *certified*: feasible",
            "samples whose walk ended with a certificate (the others would take the fallback c = 1, z = x); the c error",
            "is against the scan on the feasible samples. Each move evaluates the current facet's neighbours (padded to",
            f"the largest degree in JAX). Solves per second: one jitted, vmapped `icjax.interpolate` at batch {BATCH},",
            "the best of three rounds over the three solve kinds (the eIC rows of an axis share that axis's numbers).",
            "",
        ]
        + (
            []
            if fleet is None
            else [
                f"On the vehicle (the robust safe IC by the walk, both axes, {fleet['runs']} runs of the study's waypoint",
                "family on the nonlinear cascade, `icjax.monte_carlo`, "
                f"{fleet['seconds']:.0f} s): runs violating X or U {fleet['runs_violating_X_or_U']}, steps that took "
                f"the fallback {fleet['steps_with_fallback']} (in {fleet['runs_with_fallback']} runs), runs whose "
                f"mismatch left W {fleet['runs_with_e_outside_W']}, the most moves of one step (both axes) "
                f"{fleet['most_moves_in_a_step']}, mean J {fleet['mean_J']:.4g}. From hover, "
                + "; ".join(
                    f"{name}: fallback steps {v['fallback_steps']}, X violation {v['violation_x']:.2g}, "
                    f"U violation {v['violation_u']:.2g}, J {v['J']:.4g}"
                    for name, v in fleet["scenarios"].items()
                )
                + ".",
                "",
            ]
        )
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/facet_walk"))
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--vehicle-runs", type=int, default=0, help="also fly the walk's robust safe IC on this many vehicle runs")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = machine()
    rows = [row for kind in ("ic", "eic") for row in study(kind, args.samples)]
    fleet = vehicle(args.vehicle_runs) if args.vehicle_runs else None
    (args.out / "bench_walk.json").write_text(json.dumps({"meta": meta, "rows": rows, "vehicle": fleet}, indent=2))
    text = to_markdown(rows, meta, argv if argv is not None else sys.argv[1:], fleet)
    (args.out / "bench_walk.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
