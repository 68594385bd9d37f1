"""Monte Carlo study with ``icjax.monte_carlo``: 10^6 closed loops per controller in bounded memory.

    python experiments/monte_carlo.py --out results/monte_carlo [--runs 1000000] [--mpc 300] [--quick]
    python experiments/monte_carlo.py --out results/monte_carlo --processes 2      # 2 local processes

Plants: the paper's example (IC, eIC, saturated LQR, each safe and not) and the 3-D plant of the
tests (IC, LQR, each safe and not). Runs: ``icjax.references.paper_family`` of the controller
family's ``Omega_v``: random sine/step/triangle references scaled into 0.98 Omega_v, starts
random in 0.98 Omega_v with a third at 0.98 x a vertex (``starts="mixed"``), and a boundary
study (``starts="vertex"``, a tenth of the runs). Run ``i`` is ``family(fold_in(key(seed), i))``
for every controller, so they face the same runs; MPC (`icjax.MPC(problem)`, shrinking horizon) takes the
first ``--mpc`` of them for the J / J_MPC column. Writes ``monte_carlo.md``/``.json``, the
boundary table, histograms, and the first 10^4 per-run summaries (``runs_sample.npz``); the
full per-run arrays stay in the checkpoints (``--checkpoint``, default ``OUT/checkpoints``), so
an interrupted study resumes where it stopped.

Several hosts (JAX's own runtime; the library never initialises it, this script does): on each
of ``P`` hosts run the same command with ``--coordinator HOST0:PORT --num-processes P
--process-id I`` (``I = 0 .. P-1``; host 0 writes the results). ``--processes P`` starts ``P``
such processes on this machine (localhost, gloo CPU collectives).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path


def _distributed(args):
    """Initialise jax.distributed before any other JAX call (a script's choice)."""
    import jax

    if args.num_processes > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    jax.config.update("jax_enable_x64", True)


def _plants(quick: bool):
    import numpy as np

    import icjax
    from icjax.examples import random_plant, weights

    paper = icjax.paper_problem()
    yield (
        "paper example",
        paper,
        {
            "IC": lambda safe: icjax.design_ic(paper, safe=safe),
            "eIC": lambda safe: icjax.design_eic(paper, safe=safe),
            "LQR (saturated)": lambda safe: icjax.design_lqr(paper, safe=safe),
        },
        dict(N=150),
        icjax.MPC(paper),
    )
    if quick:
        return  # a smoke run: the paper's example only
    q = random_plant(3, 1, 1)
    hi, lo = weights(q)
    direction = np.ones(3) / np.sqrt(3.0)
    yield (
        "3-D plant of the tests",
        q,
        {
            "IC": lambda safe: icjax.design_ic(q, high=hi, low=lo, safe=safe),
            "LQR (saturated)": lambda safe: icjax.design_lqr(q, law=hi, low=lo, safe=safe),
        },
        dict(N=60, direction=direction, amplitude=(0.5, 2.0), level=(-1.0, 1.0)),
        icjax.MPC(q),
    )


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def study(args, out: Path) -> dict:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    import icjax
    from icjax import plotting
    from icjax.reporting import machine, save_figure

    lead = jax.process_index() == 0
    report = {
        "meta": {
            "command": " ".join(["python", *sys.argv]),
            "machine": machine(),
            "runs": args.runs,
            "mpc_runs": args.mpc,
            "seed": args.seed,
            "processes": jax.process_count(),
            "devices": len(jax.devices()),
        },
        "plants": {},
    }
    md = [f"# Monte Carlo: {args.runs} runs per controller (icjax.monte_carlo)", ""]
    samples = {}
    for plant, _problem, designs, family_kw, mpc in _plants(args.quick):
        domain = designs["IC"](False).domain
        rows, boundary, J = [], [], {}
        studies = [("mixed", args.runs, rows), ("vertex", max(1, args.runs // 10), boundary)]
        for starts, runs, table in studies[:1] if args.quick else studies:
            family = icjax.references.paper_family(domain, starts=starts, **family_kw)
            results = {}
            for name, design in designs.items():
                for safe in (False, True):
                    if args.quick and name != "IC":
                        continue  # a smoke run: IC, published and safe
                    label = name + (" safe" if safe else "")
                    ck = args.checkpoint / plant.replace(" ", "_") / f"{starts}-{label.replace(' ', '_')}"
                    results[label] = icjax.monte_carlo(design(safe), family, runs, key=args.seed, checkpoint=ck)
            n_mpc = min(args.mpc, runs)
            if n_mpc:
                results["MPC"] = icjax.monte_carlo(
                    mpc, family, n_mpc, key=args.seed, checkpoint=args.checkpoint / plant.replace(" ", "_") / f"{starts}-MPC"
                )
            for label, res in results.items():
                t = res.table()
                ratio = res.summary.cost[:n_mpc] / results["MPC"].summary.cost if n_mpc else np.nan
                table.append({"controller": label, **t, "mean J / J_MPC": float(np.mean(ratio)), "seconds": res.seconds})
                if starts == "mixed":
                    J[label] = res.summary.cost
                    samples[f"{plant}|{label}"] = np.stack([np.asarray(a, float)[:10_000] for a in res.summary])
        report["plants"][plant] = {"mixed": rows, "vertex": boundary}
        cols = [
            "controller",
            "runs",
            "mean J",
            "median J",
            "p90 J",
            "p99 J",
            "mean J / J_MPC",
            "runs violating X or U",
            "runs with infeasible steps",
            "runs with empty S(x)",
            "runs with filtered steps",
            "seconds",
        ]
        for title, table in (
            (f"## {plant}: starts in 0.98 Omega_v, a third at 0.98 x a vertex", rows),
            (f"### {plant}: boundary starts only (0.98 x a vertex)", boundary),
        ):
            if not table:
                continue
            md += [title, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            md += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in table]
            md += [""]
        if lead:
            tag = "paper" if plant.startswith("paper") else "3d"
            hi = np.percentile(np.concatenate(list(J.values())), 99)
            fig, ax = plt.subplots(figsize=(7, 4))
            plotting.plot_histograms(
                J, ax, bins=np.linspace(0, hi, 80), title=f"{plant}: tracking cost over {args.runs} runs per controller"
            )
            save_figure(fig, out / f"hist_J_{tag}.png")
            if "MPC" in J:
                fig, ax = plt.subplots(figsize=(7, 4))
                ratios = {label: cost[: len(J["MPC"])] / J["MPC"] for label, cost in J.items() if label != "MPC"}
                plotting.plot_histograms(
                    ratios,
                    ax,
                    bins=40,
                    density=False,
                    xlabel="J / J_MPC",
                    title=f"{plant}: cost relative to MPC on its {len(J['MPC'])} runs",
                )
                save_figure(fig, out / f"hist_ratio_{tag}.png")
    md += [
        "J of eq. (1). J / J_MPC: on the first runs, which MPC also did (same keys). Violating: a state "
        "outside X or an input outside U by more than 1e-7. Infeasible: steps where the interpolation LP had "
        "no solution (low-gain fallback); empty S(x): steps where the safe filter could not act. Seconds: "
        "the wall time of each study on this machine."
    ]
    if lead:
        (out / "monte_carlo.md").write_text("\n".join(md) + "\n")
        (out / "monte_carlo.json").write_text(json.dumps(report, indent=1, default=float))
        np.savez_compressed(out / "runs_sample.npz", fields=np.array(icjax.RunSummary._fields), **samples)
        print("\n".join(md))
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/monte_carlo"))
    ap.add_argument("--runs", type=int, default=None, help="runs per controller (default 10^6, quick 2000)")
    ap.add_argument("--mpc", type=int, default=None, help="runs for MPC, the first of the same runs (default 300, quick 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--checkpoint", type=Path, default=None, help="checkpoint folder (default OUT/checkpoints)")
    ap.add_argument("--processes", type=int, default=1, help="start this many local processes (localhost)")
    ap.add_argument("--coordinator", default="127.0.0.1:12355", help="HOST:PORT of process 0 (multi-host)")
    ap.add_argument("--num-processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    args = ap.parse_args(argv)
    args.runs = args.runs or (2000 if args.quick else 1_000_000)
    args.mpc = args.mpc if args.mpc is not None else (10 if args.quick else 300)
    args.checkpoint = args.checkpoint or args.out / "checkpoints"
    args.out.mkdir(parents=True, exist_ok=True)
    if args.processes > 1:  # this machine as P hosts: the same command per process
        given, base = list(argv if argv is not None else sys.argv[1:]), []
        while given:
            a = given.pop(0)
            if a == "--processes":
                given.pop(0)
            elif not a.startswith("--processes="):
                base.append(a)
        with socket.socket() as sock:  # a free port for the coordinator
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        cmds = [
            [
                sys.executable,
                __file__,
                *base,
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                str(args.processes),
                "--process-id",
                str(i),
            ]
            for i in range(args.processes)
        ]
        procs = [subprocess.Popen(c, env=dict(os.environ, JAX_PLATFORMS="cpu")) for c in cmds]
        codes = [p.wait() for p in procs]
        if any(codes):
            raise SystemExit(f"processes exited with {codes}")
        return None
    _distributed(args)
    t0 = time.perf_counter()
    report = study(args, args.out)
    print(f"wrote {args.out}/ in {time.perf_counter() - t0:.1f} s")
    return report


if __name__ == "__main__":
    main()
