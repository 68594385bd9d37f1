"""Monte Carlo study on the paper's example: random references and random admissible starts.

    python experiments/monte_carlo.py --out results/monte_carlo [--quick] [--count 12000] [--mpc 300]

References: the sine, step and triangle families with random amplitude, frequency, phase and
level, each scaled into 0.98 * Omega_v (the paper requires r in Omega_v). Starts: random
points of 0.98 * Omega_v (a third at 0.98 * a vertex, the hard case). Every JAX controller
(IC, eIC, saturated LQR and their safe variants) runs all ``--count`` closed loops in chunks;
MPC (ProxSuite, horizon 150, shrinking) runs the first ``--mpc`` of them, batched. Writes
``monte_carlo.md``/``.json``, per-run costs ``runs.npz`` (after every chunk, so an
interrupted run keeps its chunks) and histograms ``hist_J.png``, ``hist_ratio.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import icjax  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_paper import design, machine, write_table  # noqa: E402


def random_starts(rng, omega, count, margin=0.98):
    """Random starts in ``margin * Omega_v``, a third at ``margin *`` a vertex; and that flag."""
    V = omega.vertices()
    third = count // 3
    at_vertex = margin * V[rng.integers(0, len(V), third)]
    w = rng.dirichlet(np.ones(len(V)) * 0.5, count - third)
    inside = (w @ V) * rng.uniform(0.0, margin, (count - third, 1))
    order = rng.permutation(count)
    return np.vstack([at_vertex, inside])[order], (np.arange(count) < third)[order]


def histogram(samples: dict, path: Path, xlabel: str, ylabel: str, title: str, **hist):
    """Step histograms of ``{label: values}`` on one axes, saved as a PNG."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, values in samples.items():
        ax.hist(values, histtype="step", lw=1.3, label=label, **hist)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/monte_carlo"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--count", type=int, default=None, help="closed loops per JAX controller (default 12000)")
    ap.add_argument("--mpc", type=int, default=None, help="closed loops for MPC (default 300)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    count = args.count or (300 if args.quick else 12_000)
    n_mpc = min(count, args.mpc if args.mpc is not None else (20 if args.quick else 300))
    chunk = min(count, 3000)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    problem = icjax.paper_problem()
    ctrls = design(problem)
    omega = ctrls["IC"].omega_low
    rng = np.random.default_rng(args.seed)
    refs, families = icjax.references.random_references(rng, count, N=150, domain=omega)
    families = np.array(families)
    x0s, boundary = random_starts(rng, omega, count)

    runs = {name: {"J": [], "violating": [], "infeasible_steps": []} for name in ctrls}

    def add(run, s):
        run["J"].append(np.asarray(s.cost))
        run["violating"].append(s.violating(1e-7))
        run["infeasible_steps"].append(np.asarray(s.infeasible + s.empty + s.qp_failed))

    for lo in tqdm(range(0, count, chunk), desc="JAX controllers", unit="chunk"):
        sl = slice(lo, lo + chunk)
        for name, c in ctrls.items():
            add(runs[name], icjax.summarize(icjax.sweep(c, x0s[sl], refs[sl]), refs[sl], problem))
        np.savez(out / "runs.npz", **{f"{k}|{f}": np.concatenate(v[f]) for k, v in runs.items() for f in v})

    t_mpc = time.perf_counter()
    mpc = icjax.MPC(problem)
    runs["MPC"] = {"J": [], "violating": [], "infeasible_steps": []}
    add(runs["MPC"], icjax.summarize(mpc.simulate_batch(x0s[:n_mpc], refs[:n_mpc]), refs[:n_mpc], problem))
    t_mpc = time.perf_counter() - t_mpc
    data = {k: {f: np.concatenate(v[f]) for f in v} for k, v in runs.items()}
    np.savez(
        out / "runs.npz",
        **{f"{k}|{f}": a for k, v in data.items() for f, a in v.items()},
        families=families,
        boundary_start=boundary,
    )

    J_mpc = data["MPC"]["J"]
    header = ["controller", "runs", "mean J", "median J", "p90 J", "mean J / J_MPC (first runs)",
              "runs with violations", "runs with infeasible steps", "infeasible steps"]
    rows, summary = [], {}
    for name, d in data.items():
        ratio = d["J"][:n_mpc] / J_mpc
        row = [name, len(d["J"]), float(np.mean(d["J"])), float(np.median(d["J"])), float(np.percentile(d["J"], 90)),
               float(np.mean(ratio)), int(d["violating"].sum()), int((d["infeasible_steps"] > 0).sum()),
               int(d["infeasible_steps"].sum())]
        rows.append(row)
        summary[name] = dict(zip(header[1:], row[1:]))
        on_boundary = boundary[: len(d["J"])]
        summary[name]["boundary starts"] = {
            "runs": int(on_boundary.sum()),
            "mean J": float(np.mean(d["J"][on_boundary])) if on_boundary.any() else float("nan"),
            "runs with violations": int(d["violating"][on_boundary].sum()),
            "runs with infeasible steps": int((d["infeasible_steps"][on_boundary] > 0).sum()),
        }
        summary[name]["mean J per family"] = {
            fam: float(np.mean(d["J"][fams])) if (fams := families[: len(d["J"])] == fam).any() else float("nan")
            for fam in ("sine", "step", "triangle")
        }
    write_table(
        out,
        "monte_carlo",
        header,
        rows,
        f"Monte Carlo: {count} random references and starts in 0.98 * Omega_v (MPC: first {n_mpc})",
        "J of eq. (1). The ratio column compares each controller with MPC on the runs MPC also did. "
        "Violations: any state outside X or input outside U (tol 1e-7). Infeasible: the state left "
        "the controller's domain (interpolation LP infeasible, or S(x) empty for safe variants).",
    )
    b_header = ["controller", "boundary runs", "mean J", "runs with violations", "runs with infeasible steps"]
    b_rows = [[k, *summary[k]["boundary starts"].values()] for k in summary]
    write_table(
        out,
        "monte_carlo_boundary",
        b_header,
        b_rows,
        "Monte Carlo, boundary starts only (x0 = 0.98 * a vertex of Omega_v)",
    )
    meta = {"command": " ".join(["python", *sys.argv]), "machine": machine(), "count": count, "mpc_runs": n_mpc,
            "seconds_total": time.perf_counter() - t_start, "seconds_mpc": t_mpc}
    (out / "monte_carlo.json").write_text(json.dumps({"meta": meta, "summary": summary}, indent=2))

    bins = np.linspace(0, np.percentile(np.concatenate([d["J"] for d in data.values()]), 99), 60)
    histogram(
        {k: data[k]["J"] for k in ("IC", "eIC", "LQR (saturated)", "IC safe", "MPC")},
        out / "hist_J.png", "J (eq. (1))", "density",
        f"Tracking cost over {count} random references and starts", bins=bins, density=True,
    )
    histogram(
        {k: data[k]["J"][:n_mpc] / J_mpc for k in ("IC", "eIC", "LQR (saturated)", "IC safe", "eIC safe")},
        out / "hist_ratio.png", "J / J_MPC", "runs", f"Cost relative to MPC on {n_mpc} runs", bins=40,
    )
    print((out / "monte_carlo.md").read_text())
    print(f"wrote {out}/ in {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
