"""Tune IC's LQR weights by gradient through the whole closed loop (a driver of ``icjax.tuning``).

    python experiments/tune_weights.py --out results/tune_weights [--quick] [--steps S] [--seed K]
                                       [--variant ic|safe|both] [--tune-high]

The parameters are the log-diagonals of the low-gain weights ``(Qv, Rv)`` (with ``--tune-high``
also of ``(Q, R)``; the cost (1) keeps the problem's ``Q = I, R = 1``). Training and held-out
sets are random references of the paper's families (scaled into the initial ``Omega_v``,
``x0 = 0``). ``icjax.tuning.tune`` runs Adam on the normalised mean J plus admissibility
penalties, designing afresh between steps (see its docstring). Held-out evaluation: J before
and after (mean and per family) beside the saturated LQR and MPC (`icjax.MPC(problem)`, by default on
every held-out reference, else ``--mpc`` per family), with violating and infeasible runs.
Writes ``results.json``, ``results.md`` and ``loss.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import icjax  # noqa: E402
from icjax import tuning  # noqa: E402
from icjax.reporting import machine, save_figure  # noqa: E402

FAMILIES = ("sine", "step", "triangle")


def initial_theta(tune_high: bool) -> dict:
    W = icjax.PAPER_WEIGHTS
    names = ("low", "high") if tune_high else ("low",)
    return {f"{n}_{w}": np.log(np.diag(W[n][i])) for n in names for i, w in enumerate("qr")}


def weights_of(theta: dict) -> dict:
    """``{name: (diag(exp q), diag(exp r))}`` for every law in ``theta``."""
    names = sorted({k.rsplit("_", 1)[0] for k in theta})
    return {n: (jnp.diag(jnp.exp(theta[f"{n}_q"])), jnp.diag(jnp.exp(theta[f"{n}_r"]))) for n in names}


def report(problem, summary, refs, domain, names) -> dict:
    """Mean J and per family, violating / infeasible runs, references outside ``Omega_v``."""
    names, J = np.asarray(names), np.asarray(summary.cost)
    return {
        "J": {"mean": float(J.mean()), **{f: float(J[names == f].mean()) for f in FAMILIES if np.any(names == f)}},
        "violating": int(np.sum((np.asarray(summary.violation_x) > 1e-9) | summary.failed())),  # a NaN run is never clean
        "infeasible": int(np.sum((summary.infeasible + summary.empty + summary.qp_failed) > 0)),
        "reference_outside": int(np.sum(~np.all(np.asarray(domain.contains(refs, tol=1e-8)), axis=-1))),
        "worst_violation": float(np.max(summary.violation_x)),
    }


def markdown(res: dict) -> str:
    cfg, mach = res["config"], res["machine"]
    lines = [
        "# Tuning IC's LQR weights through the closed loop",
        "",
        f"Command: `{res['command']}`  ",
        f"Date: {res['date']}  ",
        f"Machine: {mach['platform']}, {mach['cpus']} CPUs, JAX {mach['jax']}  ",
        f"Training {cfg['train']} / held-out {cfg['test']} random references (sine/step/triangle, N = 150, x0 = 0, "
        f"seed {cfg['seed']}), {cfg['steps']} Adam steps (lr {cfg['lr']}), tuned: {', '.join(cfg['tuned'])}; "
        f"total {res['wall_s']:.0f} s.",
        "",
        f"## Held-out references ({res['mpc_runs']} with MPC): J (eq. 1), mean and per family",
        "",
        "| controller | mean J | sine | step | triangle | violating refs | infeasible refs | refs outside Omega_v |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in res["held_out"].items():
        J = s["J"]
        cells = [f"{J.get(k, float('nan')):.2f}" for k in ("mean",) + FAMILIES]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {s['violating']} | {s['infeasible']} | {s['reference_outside']} |")
    lines += ["", "## Gap closed (towards MPC on the references it ran)", ""]
    lines += [f"- {name}: {g['text']}" for name, g in res["gap_closed"].items()]
    lines += ["", "## Tuning runs", ""]
    for name, r in res["runs"].items():
        fmt = lambda w: ", ".join(f"{k} [{' '.join(f'{x:.4g}' for x in v)}]" for k, v in sorted(w.items()))  # noqa: E731
        lines.append(
            f"- {name}: {fmt(r['weights_before'])} -> {fmt(r['weights_after'])}; training mean J "
            f"{r['train_J_before']:.2f} -> {r['train_J_after']:.2f}; {r['structure_changes']} structure changes, "
            f"{r['rejected']} rejected steps ({r['design_failures']} failed designs), {r['compiles']} padded size sets; "
            f"gradient {r['time_grad_s']:.0f} s, designs {r['time_design_s']:.0f} s."
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/tune_weights")
    ap.add_argument("--quick", action="store_true", help="a smoke run, well under a minute")
    ap.add_argument("--steps", type=int, default=None, help="Adam steps (default 100, quick 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train", type=int, default=None, help="training references (default 96, quick 12)")
    ap.add_argument("--test", type=int, default=None, help="held-out references (default 150, quick 15)")
    ap.add_argument("--lr", type=float, default=0.1, help="Adam step in log-weight space")
    ap.add_argument("--variant", choices=("ic", "safe", "both"), default="both")
    ap.add_argument("--tune-high", action="store_true", help="also tune the high-gain (Q, R)")
    ap.add_argument(
        "--mpc", type=int, default=None, help="MPC on this many held-out references per family (default all, quick 1)"
    )
    args = ap.parse_args(argv)
    steps = args.steps if args.steps is not None else (5 if args.quick else 100)
    n_train = args.train or (12 if args.quick else 96)
    n_test = args.test or (15 if args.quick else 150)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    problem = icjax.paper_problem()
    theta0 = initial_theta(args.tune_high)
    domain = icjax.design_ic(problem).omega_low
    rng = np.random.default_rng(args.seed)
    train_refs, _ = icjax.references.random_references(rng, n_train, N=150, domain=domain)
    test_refs, test_names = icjax.references.random_references(rng, n_test, N=150, domain=domain)
    train_x0, test_x0 = np.zeros((n_train, 2)), np.zeros((n_test, 2))
    per_family = args.mpc if args.mpc is not None else (1 if args.quick else n_test)
    idx = np.concatenate([np.flatnonzero(np.asarray(test_names) == f)[:per_family] for f in FAMILIES])

    res = {
        "command": " ".join(["python", *sys.argv]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "config": dict(steps=steps, train=n_train, test=n_test, seed=args.seed, lr=args.lr, tuned=list(theta0), quick=args.quick),
        "held_out": {},
        "runs": {},
        "gap_closed": {},
        "mpc_runs": int(len(idx)),
    }
    held = {"saturated LQR": icjax.design_lqr(problem)}
    curves = {}
    for safe in {"ic": [False], "safe": [True], "both": [False, True]}[args.variant]:
        label = "safe IC" if safe else "IC"
        before = icjax.design_ic(problem, safe=safe)
        tuned = tuning.tune(problem, before, weights_of, theta0, train_x0, train_refs, steps=steps, lr=args.lr)
        held[f"{label} (paper weights)"], held[f"{label} (tuned)"] = before, tuned.controller
        h = curves[label] = tuned.history
        res["runs"][label] = {
            "weights_before": {k: np.exp(v).tolist() for k, v in theta0.items()},
            "weights_after": {k: np.exp(np.asarray(v)).tolist() for k, v in tuned.theta.items()},
            "train_J_before": h["mean_J"][0],
            "train_J_after": h["mean_J"][-1],
            "train_curve": h["mean_J"],
            "penalty_curve": h["penalty"],
            "lr_curve": h["lr"],
            "compiles": len(h["sizes"]),
            **{k: h[k] for k in ("structure_changes", "rejected", "design_failures", "sizes", "time_grad_s", "time_design_s")},
        }
    summaries = {name: tuning.evaluate(problem, c, test_x0, test_refs) for name, c in held.items()}
    for name, summary in summaries.items():
        res["held_out"][name] = report(problem, summary, test_refs, domain, test_names)
        res["held_out"][name]["J_on_mpc_runs"] = float(np.mean(np.asarray(summary.cost)[idx]))
    mpc = icjax.MPC(problem).simulate_batch(test_x0[idx], test_refs[idx])
    summary = icjax.summarize(mpc, test_refs[idx], problem)
    res["held_out"]["MPC"] = report(problem, summary, test_refs[idx], domain, np.asarray(test_names)[idx])
    J_mpc = res["held_out"]["MPC"]["J"]["mean"]
    for label in res["runs"]:
        b, a = (res["held_out"][f"{label} ({t})"]["J_on_mpc_runs"] for t in ("paper weights", "tuned"))
        frac = (b - a) / (b - J_mpc)
        tuned_rep = res["held_out"][f"{label} (tuned)"]
        res["gap_closed"][label] = {
            "before": b,
            "after": a,
            "MPC": J_mpc,
            "fraction": frac,
            "text": f"mean J {b:.2f} -> {a:.2f} vs MPC {J_mpc:.2f}: {100 * frac:.1f}% of the gap closed; tuned controller "
            f"on the held-out set: {tuned_rep['violating']} violating, {tuned_rep['infeasible']} infeasible references",
        }

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, h in curves.items():
        ax.plot(h["step"], h["mean_J"], label=label)
    ax.set_xlabel("Adam step")
    ax.set_ylabel(f"mean J over {n_train} training references")
    ax.set_title(f"IC weights ({', '.join(theta0)}) tuned through the closed loop", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, out / "loss.png", dpi=120)
    res["wall_s"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(res, indent=2, default=float))
    (out / "results.md").write_text(markdown(res))
    print(markdown(res))
    return res


if __name__ == "__main__":
    main()
