"""A prototype of a closed-form solve without the full facet scan (issue 28, part 3), in NumPy,
measured on the rate model's robust safe IC (both axes).

    python experiments/facet_walk.py --out results/facet_walk [--samples 20000]

The idea. For a fixed reference, ``c*(x) = max_j l_j(x)`` over the facets of ``P + O`` with
``den_j > 0``, ``l_j = num_j / den_j`` affine in ``x`` (module docstring of
`icjax.pairs.closed_form`): the lower hull of the Cayley polytope ``conv((P', 1), (O', 0))``,
whose regions tile ``conv(P' U O')``, with one more region, ``O'`` itself (``c = 0``).

* **Lower bound:** every facet ``j`` with ``den_j > 0`` gives ``c* >= l_j(x)`` (its inequality
  holds on every ``c (P + p) + (1 - c)(O + o)``).
* **Certificate:** if a cell of facet ``j`` has all weights ``>= 0`` at ``c_j = l_j(x)``, then
  ``x`` lies in ``c_j (P + p) + (1 - c_j)(O + o)``, so ``c* = c_j``: exact, checked on one facet.
* **Walk:** ascend ``l_j(x)`` over the facet graph of ``P + O`` (neighbours share a ridge). For a
  max of affine functions a local maximum over the region graph is the global one, but the
  graph must include the region ``c = 0``, which touches the facets with the normals of ``O``'s
  facets. So the walk starts at the best of those (the ``c = 0`` test on ``O``'s rows computes
  their ``num_j`` anyway) and climbs.

Measured here on random ``(x, r)`` with ``0 < c* < 1`` (states around and beyond ``Omega_v``,
references inside it): how many walks end certified, how many facets they evaluate (the start
set included, every neighbour of every visited facet counted), and ``|c - c*|`` against the full
scan (`icjax.pairs.closed_form.solve_pair`). Writes ``facet_walk.md`` and ``facet_walk.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from icjax import quadrotor  # noqa: E402
from icjax.examples import states_and_references  # noqa: E402
from icjax.pairs.closed_form import minkowski_hull, solve_pair  # noqa: E402
from icjax.pairs.facet_walk import facet_graph  # noqa: E402
from icjax.reporting import machine, markdown_table  # noqa: E402


def walk(pair, nbrs, bottom, x, r, tol):
    """The certified walk at ``(x, r)`` for IC's pair (outer offset 0, inner offset ``r``):
    ``(c, certified, facets evaluated)``."""
    a, hP, hO = pair["normals"], pair["h_outer"], pair["h_inner"]

    def ratio(js):
        den = hP[js] - hO[js] - a[js] @ r
        return np.where(den > tol, (a[js] @ (x - r) - hO[js]) / np.where(den > tol, den, 1.0), -np.inf)

    rb = ratio(bottom)
    j, best, evaluated = int(bottom[np.argmax(rb)]), float(rb.max()), len(bottom)
    while True:
        around = nbrs[j]
        ra = ratio(around)
        evaluated += len(around)
        k = int(np.argmax(ra))
        if ra[k] <= best:
            break
        j, best = int(around[k]), float(ra[k])
    c = min(max(best, 0.0), 1.0)
    rhs = np.concatenate([x - (1.0 - c) * r, [c, 1.0 - c]])
    start, count = pair["cell_start"][j], pair["cell_count"][j]
    weights = pair["cell_pinv"][start : start + count] @ rhs
    return c, bool(weights.min(axis=1).max() >= -1e-9), evaluated


def study(count: int) -> list:
    ic = quadrotor.designs(N=100, kinds=("ic",), solver="closed_form")["ic"]
    rows = []
    for axis, ctrl in (("lateral", ic.lateral), ("vertical", ic.vertical)):
        pair = jax.device_get(ctrl.pairs[0])
        arrays = {
            k: np.asarray(getattr(pair, k)) for k in ("normals", "h_outer", "h_inner", "cell_pinv", "cell_start", "cell_count")
        }
        V_outer, V_inner = np.asarray(ctrl.omega_low.vertices()), np.asarray(ctrl.omega_high.vertices())
        graph = facet_graph(arrays["normals"], minkowski_hull(V_outer, V_inner))  # the library's (-1 padded)
        nbrs = [row[row >= 0] for row in graph]
        F_inner = np.asarray(ctrl.omega_high.F)
        F_inner = F_inner / np.linalg.norm(F_inner, axis=1, keepdims=True)
        bottom = np.unique(np.argmax(F_inner @ arrays["normals"].T, axis=1))  # the facets next to c = 0
        x, r = states_and_references(ctrl.omega_low.vertices(), count, seed=7)
        full = jax.jit(jax.vmap(lambda x, r, p=pair: solve_pair(p, x, 0 * x, r)))(jnp.asarray(x), jnp.asarray(r))
        c_full, feasible = np.asarray(full.c), np.asarray(full.feasible)
        keep = feasible & (c_full > 1e-9) & (c_full < 1 - 1e-9)
        tol = 1e-12 * float(np.asarray(pair.tol_scale))
        out = [walk(arrays, nbrs, bottom, x[i], r[i], tol) for i in np.flatnonzero(keep)]
        c, certified, evaluated = (np.array(v) for v in zip(*out))
        degree = np.array([len(n) for n in nbrs])
        rows.append(
            {
                "axis": axis,
                "facets": len(nbrs),
                "degree_mean": float(degree.mean()),
                "degree_max": int(degree.max()),
                "start_facets": len(bottom),
                "samples": int(keep.sum()),
                "certified": int(certified.sum()),
                "evaluated_mean": float(evaluated.mean()),
                "evaluated_p99": float(np.percentile(evaluated, 99)),
                "evaluated_max": int(evaluated.max()),
                "max_c_error": float(np.abs(c - c_full[keep])[certified].max()),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def to_markdown(rows, meta, argv) -> str:
    header = ["axis", "facets", "degree mean / max", "start facets", "samples (0 < c* < 1)", "certified"]
    header += ["facets evaluated mean / p99 / max", "max abs c err (certified)"]
    table = [
        [r["axis"], r["facets"], f"{r['degree_mean']:.1f} / {r['degree_max']}", r["start_facets"], r["samples"], r["certified"]]
        + [f"{r['evaluated_mean']:.0f} / {r['evaluated_p99']:.0f} / {r['evaluated_max']}", f"{r['max_c_error']:.1e}"]
        for r in rows
    ]
    return "\n".join(
        [
            "# A certified facet walk instead of the full scan (prototype, rate model's robust safe IC)",
            "",
            f"`python experiments/facet_walk.py {' '.join(argv)}`; {meta['platform']}, {meta['cpus']} CPUs, "
            f"JAX {meta['jax']}, {meta['date']}.",
            "",
            *markdown_table(header, table, fmt=str),
            "",
            "The walk starts at the best of the facets with the normals of Omega_o's facets (*start facets*, the region",
            "c = 0's neighbours) and climbs num_j / den_j over the facet graph; *certified*: the facet where it stops has",
            "a cell with non-negative weights (then c is exact); the error is against the full scan. The full scan",
            "evaluates every facet twice.",
            "",
        ]
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/facet_walk"))
    ap.add_argument("--samples", type=int, default=20_000)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = machine()
    rows = study(args.samples)
    (args.out / "facet_walk.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    (args.out / "facet_walk.md").write_text(to_markdown(rows, meta, argv if argv is not None else sys.argv[1:]))
    print(to_markdown(rows, meta, []))


if __name__ == "__main__":
    main()
