"""Tune IC's LQR weights by gradient through the whole closed loop (issue 6).

    python experiments/tune_weights.py --out results/tune_weights [--quick] [--steps S] [--seed K]
                                       [--variant ic|safe|both] [--tune-high]

The parameters are the log-diagonals of the low-gain weights ``(Qv, Rv)`` (with
``--tune-high`` also of ``(Q, R)``; the cost (1) keeps the problem's ``Q = I, R = 1``). The
loss is the mean tracking cost (1) over a training set of random references of the paper's
families (``icjax.references.random_references``, scaled into the initial ``Omega_v``,
``x0 = 0``), divided by its initial value, plus two smooth penalties that keep the tuned
controller admissible: the squared excess ``relu(F z - g)^2`` (summed over rows and samples)
of the references over ``Omega_v(theta)`` (the paper requires ``r in Omega_v``) and of the
states over ``X``. Its gradient is exact:
``icjax.redesign`` re-evaluates the whole controller (DARE, invariant sets, Minkowski facets,
cells, safety filter) in JAX for the frozen structure, and one ``jax.value_and_grad`` runs the
batched closed loop (``simulate_batch``).

Between Adam steps the offline design (``design_ic``) runs at the new weights: if it fails
(sets not nested) or its closed loop on the training set has more violating / infeasible
references than the initial one, the step is rejected and the step size halved (it grows back
by 25% per accepted step); if its combinatorial structure differs (``structure_changed``),
tuning continues from it. Controllers are padded to fixed sizes (``icjax._redesign.dynamic``),
so a new structure costs no recompilation unless it outgrows the sizes.

Evaluation on held-out references of the same distribution: J before/after (mean and per
family), beside the saturated LQR (``design_lqr``) and MPC (``icjax._mpc.MPC``, when it is
importable; by default on every held-out reference, as it takes ~0.04 s per reference, else
``--mpc`` per family); constraint violations and infeasible steps are counted for every
controller. Writes ``results.json``, ``results.md`` and ``loss.png`` into ``--out``.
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

import jax

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from tqdm import tqdm  # noqa: E402

import icjax  # noqa: E402
from icjax._redesign import dynamic, grow_sizes, redesign, sizes_of, structure_changed  # noqa: E402

FAMILIES = ("sine", "step", "triangle")
VIOLATION_TOL = 1e-9  # X violation counted above this (the sets are exact to ~1e-12)
PENALTY = 100.0  # weight of the admissibility penalties relative to the normalised J


def machine() -> dict:
    return {
        "node": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "optax": optax.__version__,
        "devices": [str(d) for d in jax.devices()],
    }


# ---------------------------------------------------------------------------- parameters
def initial_theta(tune_high: bool) -> dict:
    W = icjax.PAPER_WEIGHTS
    theta = {"low_q": np.log(np.diag(W["low"][0])), "low_r": np.log(np.diag(W["low"][1]))}
    if tune_high:
        theta |= {"high_q": np.log(np.diag(W["high"][0])), "high_r": np.log(np.diag(W["high"][1]))}
    return {k: jnp.asarray(v) for k, v in theta.items()}


def weights_of(theta: dict):
    """``(high, low)`` weight pairs from log-diagonals (``high`` None when not tuned)."""
    low = (jnp.diag(jnp.exp(theta["low_q"])), jnp.diag(jnp.exp(theta["low_r"])))
    high = (jnp.diag(jnp.exp(theta["high_q"])), jnp.diag(jnp.exp(theta["high_r"]))) if "high_q" in theta else None
    return high, low


def numpy_weights(theta: dict):
    high, low = weights_of({k: np.asarray(v) for k, v in theta.items()})
    as_np = lambda w: None if w is None else tuple(np.asarray(a) for a in w)  # noqa: E731
    return as_np(high), as_np(low)


def describe(theta: dict) -> dict:
    return {k: np.exp(np.asarray(v)).tolist() for k, v in theta.items()}


# ---------------------------------------------------------------------------- design and loss
def design(problem, theta: dict, safe: bool):
    high, low = numpy_weights(theta)
    return icjax.design_ic(problem, high=high, low=low, safe=safe)


def make_loss(problem):
    Q, R = problem.Q, problem.R
    Fx, gx = jnp.asarray(problem.X.F), jnp.asarray(problem.X.g)

    def loss(theta, ctrl, structure, x0s, refs, scale):
        high, low = weights_of(theta)
        c = redesign(ctrl, high=high, low=low, structure=structure)
        tr = icjax.simulate_batch(c, x0s, refs)
        J = icjax.tracking_cost(tr.x, tr.u, refs, Q, R)
        # Smooth admissibility penalties (zero when admissible): references in Omega_v(theta)
        # (padding rows read 0'x <= 1), states in X.
        out_ref = jax.nn.relu(jnp.einsum("pn,bkn->bkp", c.omega_low.F, refs) - c.omega_low.g)
        out_x = jax.nn.relu(jnp.einsum("pn,bkn->bkp", Fx, tr.x) - gx)
        penalty = jnp.mean(jnp.sum(out_ref**2, axis=(1, 2)) + jnp.sum(out_x**2, axis=(1, 2)))
        return jnp.mean(J) / scale + PENALTY * penalty, (J, penalty)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def closed_loop_report(problem, ctrl, x0s, refs) -> dict:
    tr = icjax.simulate_batch(ctrl, x0s, refs)
    J = np.asarray(icjax.tracking_cost(tr.x, tr.u, refs, problem.Q, problem.R))
    viol = np.asarray(problem.X.violation(np.asarray(tr.x))).max(axis=1)
    return {
        "J": J,
        "violating": int(np.sum(viol > VIOLATION_TOL)),
        "worst_violation": float(viol.max()),
        "infeasible": int(np.sum(np.asarray(tr.infeasible).any(axis=1))),
        "reference_outside": int(np.sum(np.asarray(tr.reference_outside).any(axis=1)))
        if tr.reference_outside is not None
        else 0,
    }


def bad_count(rep: dict) -> int:
    return rep["violating"] + rep["infeasible"]


# ---------------------------------------------------------------------------- tuning
def tune(problem, safe: bool, theta0: dict, train, steps: int, lr: float, label: str):
    """Adam on the normalised training loss, re-designing between steps (see module docstring)."""
    x0s, refs = train
    vg = make_loss(problem)
    theta = theta0
    current = design(problem, theta, safe)
    sizes = grow_sizes(sizes_of(current))
    tmpl, st = dynamic(current, sizes)
    rep0 = closed_loop_report(problem, tmpl, x0s, refs)
    scale = float(np.mean(rep0["J"]))
    current_bad = bad_count(rep0)
    # Adam with an injectable step: a rejected step halves it (the next candidate differs),
    # each accepted one lets it grow back by 25%, up to lr.
    opt = optax.inject_hyperparams(optax.adam)(learning_rate=lr)
    state = opt.init(theta)
    history = {
        "step": [],
        "mean_J": [],
        "penalty": [],
        "lr": [],
        "structure_changes": 0,
        "rejected": 0,
        "design_failures": 0,
        "sizes": [dict(sizes)],
    }
    t_grad = t_design = 0.0
    bar = tqdm(range(steps + 1), desc=f"tune {label}", leave=False)
    for step in bar:
        t0 = time.perf_counter()
        (_, (J, pen)), grad = vg(theta, tmpl, st, x0s, refs, scale)
        J = np.asarray(J)
        t_grad += time.perf_counter() - t0
        step_lr = float(state.hyperparams["learning_rate"])
        history["step"].append(step)
        history["mean_J"].append(float(J.mean()))
        history["penalty"].append(float(pen))
        history["lr"].append(step_lr)
        bar.set_postfix(
            J=f"{J.mean():.2f}", pen=f"{float(pen):.1e}", lr=f"{step_lr:.3f}", changes=history["structure_changes"]
        )
        if step == steps:
            break
        updates, new_state = opt.update(grad, state, theta)
        cand = optax.apply_updates(theta, updates)
        t0 = time.perf_counter()
        accepted = False
        try:
            fresh = design(problem, cand, safe)
            fsizes = grow_sizes(sizes_of(fresh), sizes)
            ftmpl, fst = dynamic(fresh, fsizes)
            accepted = bad_count(closed_loop_report(problem, ftmpl, x0s, refs)) <= current_bad
        except ValueError:
            history["design_failures"] += 1  # e.g. Omega_high no longer inside Omega_low
        t_design += time.perf_counter() - t0
        if not accepted:
            history["rejected"] += 1
            state.hyperparams["learning_rate"] = jnp.asarray(0.5 * step_lr)
            continue
        theta, state = cand, new_state
        state.hyperparams["learning_rate"] = jnp.asarray(min(lr, 1.25 * step_lr))
        if structure_changed(current, fresh):
            # The frozen structure is stale at the new weights: continue from the fresh design.
            history["structure_changes"] += 1
            current, sizes, tmpl, st = fresh, fsizes, ftmpl, fst
            if sizes != history["sizes"][-1]:
                history["sizes"].append(dict(sizes))
    bar.close()
    history["time_grad_s"] = t_grad
    history["time_design_s"] = t_design
    return theta, history


# ---------------------------------------------------------------------------- evaluation
def per_family(J: np.ndarray, names) -> dict:
    names = np.asarray(names)
    out = {"mean": float(np.mean(J))}
    for fam in FAMILIES:
        if np.any(names == fam):
            out[fam] = float(np.mean(J[names == fam]))
    return out


def summary(rep: dict, names) -> dict:
    return {
        "J": per_family(rep["J"], names),
        "violating": rep["violating"],
        "infeasible": rep["infeasible"],
        "reference_outside": rep["reference_outside"],
        "worst_violation": rep["worst_violation"],
    }


def run_mpc(problem, x0s, refs):
    """MPC on a subset, if the module exists and works; else the reason."""
    try:
        from icjax._mpc import MPC
    except Exception as err:  # another engineer's module: absent or broken is reported, not fatal
        return None, f"icjax._mpc.MPC not importable: {err!r}"
    try:
        mpc = MPC(problem)
        trajs = [mpc.simulate(x0, r) for x0, r in zip(x0s, refs)]
    except Exception as err:
        return None, f"MPC failed: {err!r}"
    x = np.stack([np.asarray(t.x) for t in trajs])
    u = np.stack([np.asarray(t.u) for t in trajs])
    viol = np.asarray(problem.X.violation(x)).max(axis=1)
    infeasible = np.stack([np.asarray(t.infeasible) for t in trajs]).any(axis=1)
    return {
        "J": np.asarray(icjax.tracking_cost(x, u, refs, problem.Q, problem.R)),
        "violating": int(np.sum(viol > VIOLATION_TOL)),
        "worst_violation": float(viol.max()),
        "infeasible": int(np.sum(infeasible)),
        "reference_outside": 0,
    }, None


def subset(names, per_family_count: int) -> np.ndarray:
    names = np.asarray(names)
    return np.concatenate([np.flatnonzero(names == f)[:per_family_count] for f in FAMILIES])


def markdown(results: dict) -> str:
    mach, cfg = results["machine"], results["config"]
    lines = [
        "# Tuning IC's LQR weights through the closed loop",
        "",
        f"Command: `{results['command']}`  ",
        f"Date: {results['date']}  ",
        f"Machine: {mach['node']}, {mach['processor']}, {mach['affinity']} usable cores, "
        f"JAX {mach['jax']} ({mach['devices'][0]})  ",
        f"Training {cfg['train']} / held-out {cfg['test']} random references (sine/step/triangle, N = 150, "
        f"x0 = 0, seed {cfg['seed']}), {cfg['steps']} Adam steps (lr {cfg['lr']}), tuned: {', '.join(cfg['tuned'])}; "
        f"total {results['wall_s']:.0f} s.",
        "",
        "## Held-out references: J (eq. 1), mean and per family",
        "",
        "| controller | mean J | sine | step | triangle | violating refs | infeasible refs | refs outside Omega_v |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in results["held_out"].items():
        J = s["J"]
        lines.append(
            f"| {name} | {J['mean']:.2f} | {J.get('sine', float('nan')):.2f} | {J.get('step', float('nan')):.2f} | "
            f"{J.get('triangle', float('nan')):.2f} | {s['violating']} | {s['infeasible']} | {s['reference_outside']} |"
        )
    if results["mpc_subset"].get("error"):
        lines += ["", f"MPC not run: {results['mpc_subset']['error']}"]
    elif results["mpc_subset"]["count"] == results["config"]["test"]:
        lines += ["", "(MPC ran on every held-out reference: its row is in the table above.)"]
    else:
        lines += ["", f"## Beside MPC ({results['mpc_subset']['count']} of the held-out references)", ""]
        lines += [
            "| controller | mean J | sine | step | triangle | violating refs | infeasible refs |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, s in results["mpc_subset"]["controllers"].items():
            J = s["J"]
            lines.append(
                f"| {name} | {J['mean']:.2f} | {J.get('sine', float('nan')):.2f} | {J.get('step', float('nan')):.2f} | "
                f"{J.get('triangle', float('nan')):.2f} | {s['violating']} | {s['infeasible']} |"
            )
    lines += ["", "## Gap closed", ""]
    for name, g in results["gap_closed"].items():
        lines.append(f"- {name}: {g['text']}")
    lines += [
        "",
        "## Tuning runs",
        "",
        "Weights are the diagonals of Qv, Rv (low) and Q, R (high). A step is rejected when the fresh design at the",
        "new weights fails or has more violating/infeasible training references than the initial design (then the",
        "step size halves); a structure change is a fresh design whose sets/facets/cells differ (tuning continues",
        "from it, in the same compiled loss while it fits the padded sizes).",
        "",
    ]

    def fmt(w):
        return ", ".join(f"{k} [{' '.join(f'{x:.4g}' for x in v)}]" for k, v in sorted(w.items()))

    for name, r in results["runs"].items():
        lines.append(
            f"- {name}: {fmt(r['weights_before'])} -> {fmt(r['weights_after'])}; training mean J "
            f"{r['train_J_before']:.2f} -> {r['train_J_after']:.2f}; {r['structure_changes']} structure changes, "
            f"{r['rejected']} rejected steps ({r['design_failures']} failed designs), "
            f"{r['compiles']} padded size sets; "
            f"gradient {r['time_grad_s']:.0f} s, designs {r['time_design_s']:.0f} s."
        )
    lines.append("")
    return "\n".join(lines)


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
        "--mpc",
        type=int,
        default=None,
        help="MPC on this many held-out references per family (default all, quick 1; 0: none)",
    )
    args = ap.parse_args(argv)
    steps = args.steps if args.steps is not None else (5 if args.quick else 100)
    n_train = args.train or (12 if args.quick else 96)
    n_test = args.test or (15 if args.quick else 150)
    n_mpc = args.mpc if args.mpc is not None else (1 if args.quick else n_test)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    problem = icjax.paper_problem()
    theta0 = initial_theta(args.tune_high)
    base = design(problem, theta0, safe=False)
    rng = np.random.default_rng(args.seed)
    train_refs, train_names = icjax.references.random_references(rng, n_train, N=150, domain=base.omega_low)
    test_refs, test_names = icjax.references.random_references(rng, n_test, N=150, domain=base.omega_low)
    train = (jnp.zeros((n_train, problem.n)), jnp.asarray(train_refs))
    test_x0 = np.zeros((n_test, problem.n))

    variants = {"ic": [False], "safe": [True], "both": [False, True]}[args.variant]
    results = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "config": {
            "steps": steps,
            "train": n_train,
            "test": n_test,
            "seed": args.seed,
            "lr": args.lr,
            "penalty": PENALTY,
            "tuned": list(theta0),
            "quick": args.quick,
        },
        "runs": {},
        "held_out": {},
    }
    lqr = icjax.design_lqr(problem)
    results["held_out"]["saturated LQR"] = summary(closed_loop_report(problem, lqr, test_x0, test_refs), test_names)
    tuned_ctrls, curves = {}, {}
    for safe in variants:
        label = "safe IC" if safe else "IC"
        before = design(problem, theta0, safe)
        theta, hist = tune(problem, safe, theta0, train, steps, args.lr, label)
        after = design(problem, theta, safe)
        tuned_ctrls[label] = (before, after)
        for tag, c in (("paper weights", before), ("tuned", after)):
            rep = closed_loop_report(problem, c, test_x0, test_refs)
            results["held_out"][f"{label} ({tag})"] = summary(rep, test_names)
        curves[label] = hist
        results["runs"][label] = {
            "weights_before": describe(theta0),
            "weights_after": describe(theta),
            "train_J_before": hist["mean_J"][0],
            "train_J_after": hist["mean_J"][-1],
            "train_curve": hist["mean_J"],
            "penalty_curve": hist["penalty"],
            "structure_changes": hist["structure_changes"],
            "design_failures": hist["design_failures"],
            "lr_curve": hist["lr"],
            "rejected": hist["rejected"],
            "compiles": len(hist["sizes"]),
            "sizes": hist["sizes"],
            "time_grad_s": hist["time_grad_s"],
            "time_design_s": hist["time_design_s"],
        }

    # MPC (and every controller again) on a subset of the held-out set.
    idx = subset(test_names, n_mpc) if n_mpc > 0 else np.zeros(0, dtype=int)
    sub_names = [test_names[i] for i in idx]
    mpc_rep, err = run_mpc(problem, test_x0[idx], test_refs[idx]) if len(idx) else (None, "not requested (--mpc 0)")
    results["mpc_subset"] = {"count": int(len(idx)), "error": err, "controllers": {}}
    if mpc_rep is not None:
        results["mpc_subset"]["controllers"]["MPC"] = summary(mpc_rep, sub_names)
        if len(idx) == n_test:
            results["held_out"]["MPC"] = results["mpc_subset"]["controllers"]["MPC"]
        results["mpc_subset"]["controllers"]["saturated LQR"] = summary(
            closed_loop_report(problem, lqr, test_x0[idx], test_refs[idx]), sub_names
        )
        for label, (before, after) in tuned_ctrls.items():
            for tag, c in (("paper weights", before), ("tuned", after)):
                results["mpc_subset"]["controllers"][f"{label} ({tag})"] = summary(
                    closed_loop_report(problem, c, test_x0[idx], test_refs[idx]), sub_names
                )

    # Gap closed: towards MPC on the subset where MPC ran, else towards the best baseline (LQR).
    results["gap_closed"] = {}
    for label in tuned_ctrls:
        if mpc_rep is not None:
            table, ref_name = results["mpc_subset"]["controllers"], "MPC"
        else:
            table, ref_name = results["held_out"], "saturated LQR"
        b, a, r = (table[k]["J"]["mean"] for k in (f"{label} (paper weights)", f"{label} (tuned)", ref_name))
        frac = (b - a) / (b - r) if b != r else float("nan")
        held = results["held_out"][f"{label} (tuned)"]
        ok = held["violating"] == 0 and held["infeasible"] == 0
        results["gap_closed"][label] = {
            "reference": ref_name,
            "before": b,
            "after": a,
            "reference_J": r,
            "fraction": frac,
            "goal_half_met": bool(frac >= 0.5),
            "held_out_admissible": ok,
            "text": (
                f"mean J {b:.2f} -> {a:.2f} vs {ref_name} {r:.2f}: {100 * frac:.1f}% of the gap closed "
                f"({'meets' if frac >= 0.5 else 'does NOT meet'} the 50% goal); tuned controller on the held-out set: "
                f"{held['violating']} violating, {held['infeasible']} infeasible references"
            ),
        }

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, hist in curves.items():
        ax.plot(hist["step"], hist["mean_J"], label=label)
    ax.set_xlabel("Adam step")
    ax.set_ylabel(f"mean J over {n_train} training references")
    ax.set_title(f"IC weights ({', '.join(theta0)}) tuned through the closed loop", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120)
    plt.close(fig)

    results["wall_s"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return results


if __name__ == "__main__":
    main()
