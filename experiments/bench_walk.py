"""The facet walk against the closed form's full scan and the active set, at the vehicle's size:
the rate model's robust safe IC and eIC (`icjax.quadrotor.designs`), both axes (issue 28, part 3).

    python experiments/bench_walk.py --out results/facet_walk [--samples 10000]

Per kind, axis and pair, on ``--samples`` random ``(x, r)`` (states around and beyond
``Omega_v``, references inside it; `icjax.examples.states_and_references`): whether the walk
(`icjax.pairs.facet_walk.walk_pair`, cold: no last facet) decides feasibility as the scan does,
``max |c_walk - c_scan|`` where feasible, the share certified (the rest would take the fallback
``c = 1``), its moves (mean, 99th percentile, max) and the facets it evaluates (the start set,
then each move's neighbours); then the batched solves per second of one jitted, vmapped
`icjax.interpolate` at batch 4096 for the three solve kinds, measured alternately in one run.
Writes ``bench_walk.md`` and ``bench_walk.json`` into ``--out``.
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

            (c, _, feasible, certified, _, moves), scan = jax.jit(jax.vmap(both))(jnp.asarray(x), jnp.asarray(r))
            c, feasible, certified, moves = (np.asarray(v) for v in (c, feasible, certified, moves))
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
                    "solves_per_s": speed,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def to_markdown(rows, meta, argv) -> str:
    header = ["kind", "axis", "pair", "facets", "degree mean / max", "start facets", "feasible of samples"]
    header += ["disagree", "certified", "max abs c err", "moves mean / p99 / max"]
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
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/facet_walk"))
    ap.add_argument("--samples", type=int, default=10_000)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = machine()
    rows = [row for kind in ("ic", "eic") for row in study(kind, args.samples)]
    (args.out / "bench_walk.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    text = to_markdown(rows, meta, argv if argv is not None else sys.argv[1:])
    (args.out / "bench_walk.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
