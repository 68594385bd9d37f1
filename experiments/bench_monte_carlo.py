"""Benchmark of ``icjax.monte_carlo`` (a benchmark, not a test): throughput, memory, processes.

    python experiments/bench_monte_carlo.py --out results [--quick]

Measured in one run, on the paper's example (float64, 150-step closed loops):

1. runs/s and controller-steps/s of ``monte_carlo`` (references drawn on the device, summaries
   folded in the loop, controller compiled in) against ``simulate_batch`` at batch 8192
   (references given, trajectories returned), for IC, safe IC and eIC; both compiled and
   warmed up first (a repeated study reuses its compiled chunk);
2. peak resident memory (``ru_maxrss`` of a fresh process) of studies of 10^4, 10^5 and 10^6
   runs, beside ``sweep`` over NumPy references (what the first round's script did) at 10^4
   and 10^5 runs;
3. one process against two processes on localhost (``jax.distributed``, gloo), and one process
   with two host devices, on the same study.

Writes ``bench_monte_carlo.md`` and ``bench_monte_carlo.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PRELUDE = """
import json, resource, sys, time
import jax
{distributed}
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np, icjax
P = icjax.paper_problem()
CTRLS = {{"IC": lambda: icjax.design_ic(P), "IC safe": lambda: icjax.design_ic(P, safe=True), "eIC": lambda: icjax.design_eic(P)}}
"""


def python(code: str, *args, env=None) -> dict:
    """Run ``code`` after the prelude in a fresh process with ``args``; its last line is JSON."""
    src = textwrap.dedent(PRELUDE.format(distributed="")) + textwrap.dedent(code)
    res = subprocess.run(
        [sys.executable, "-c", src, *map(str, args)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu", **(env or {})),
    )
    if res.returncode:
        raise RuntimeError(res.stderr[-3000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


THROUGHPUT = """
name, runs = sys.argv[1], [int(v) for v in sys.argv[2:3]]  # controller, study size
ctrl = CTRLS[name]()
fam = icjax.references.paper_family(ctrl.domain)
x0, refs = jax.jit(jax.vmap(fam))(jax.random.split(jax.random.key(1), 8192))
sim = lambda: icjax.simulate_batch(ctrl, x0, refs).x.block_until_ready()
sim()
t = []
for _ in range(5):
    t0 = time.perf_counter(); sim(); t.append(time.perf_counter() - t0)
icjax.monte_carlo(ctrl, fam, 8192, progress=False)  # compile (the chunk of 8 blocks is reused below)
mc = []
for _ in range(3):
    t0 = time.perf_counter(); icjax.monte_carlo(ctrl, fam, runs[0], progress=False); mc.append(time.perf_counter() - t0)
print(json.dumps({"simulate_batch runs/s": 8192 / float(np.median(t)), "monte_carlo runs/s": runs[0] / float(np.median(mc)), "seconds": mc}))
"""

MEMORY = """
mode, runs = sys.argv[1], int(sys.argv[2])
ctrl = icjax.design_ic(P, safe=True)
t0 = time.perf_counter()
if mode == "monte_carlo":
    res = icjax.monte_carlo(ctrl, icjax.references.paper_family(ctrl.domain), runs, progress=False)
    J = float(res.summary.cost.mean())
else:  # the first round's way: NumPy references, one sweep, trajectories back
    refs, _ = icjax.references.random_references(np.random.default_rng(0), runs, domain=ctrl.omega_low)
    tr = icjax.sweep(ctrl, np.zeros((runs, 2)), refs)
    J = float(icjax.tracking_cost(tr.x, tr.u, refs, P.Q, P.R).mean())
print(json.dumps({"peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "seconds": time.perf_counter() - t0, "mean J": J}))
"""

PROCESSES = """
runs = int(sys.argv[1])  # then, with two processes, the process id
ctrl = icjax.design_ic(P, safe=True)
fam = icjax.references.paper_family(ctrl.domain)
icjax.monte_carlo(ctrl, fam, 2048 * len(jax.devices()), progress=False)  # compile and warm up
t0 = time.perf_counter()
res = icjax.monte_carlo(ctrl, fam, runs, progress=False)
dt = time.perf_counter() - t0
print(json.dumps({"runs/s": runs / dt, "seconds": dt, "processes": jax.process_count(), "devices": len(jax.devices()),
                  "digest": float(np.sum(res.summary.cost))}))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def two_processes(runs: int) -> dict:
    port = free_port()
    dist = (
        'jax.config.update("jax_cpu_collectives_implementation", "gloo")\n'
        f'jax.distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id=int(sys.argv[-1]))'
    )
    src = textwrap.dedent(PRELUDE.format(distributed=dist)) + textwrap.dedent(PROCESSES)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", src, str(runs), str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=dict(os.environ, JAX_PLATFORMS="cpu"),
        )
        for i in range(2)
    ]
    outs = [p.communicate() for p in procs]
    if any(p.returncode for p in procs):
        raise RuntimeError(outs[0][1][-2000:] + outs[1][1][-2000:])
    return json.loads(outs[0][0].strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    from icjax.reporting import machine

    sizes = (2 * 8192,) if args.quick else (16 * 8192,)
    rows = []
    for name in ("IC", "IC safe", "eIC"):
        r = python(THROUGHPUT, name, *sizes)
        rows.append({"controller": name, **r, "ratio": r["monte_carlo runs/s"] / r["simulate_batch runs/s"]})
        print(rows[-1], flush=True)
    memory = []
    for mode, counts in (("monte_carlo", (10_000, 100_000, 1_000_000)), ("sweep", (10_000, 100_000))):
        for n in counts if not args.quick else counts[:2]:
            m = python(MEMORY, mode, n)
            memory.append({"mode": mode, "runs": n, **m})
            print(memory[-1], flush=True)
    runs = 16_384 if args.quick else 262_144
    procs = [
        {"layout": "1 process, 1 device", **python(PROCESSES, runs)},
        {
            "layout": "1 process, 2 host devices",
            **python(PROCESSES, runs, env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}),
        },
        {"layout": "2 processes on localhost (gloo)", **two_processes(runs)},
    ]
    print(procs, flush=True)
    meta = {"command": " ".join(["python", *sys.argv]), "machine": machine()}
    md = [
        "# bench_monte_carlo: icjax.monte_carlo on the paper's example (float64, 150 steps)",
        "",
        f"Command: `{meta['command']}`  ",
        f"Machine: {meta['machine']['platform']}, {meta['machine']['cpus']} CPUs, JAX {meta['machine']['jax']}  ",
        f"Date: {meta['machine']['date']}",
        "",
        "## Throughput: monte_carlo (summaries only) vs simulate_batch at 8192",
        "",
        "| controller | simulate_batch [runs/s] | monte_carlo [runs/s] | monte_carlo [M steps/s] | ratio |",
        "|---|---|---|---|---|",
    ]
    md += [
        f"| {r['controller']} | {r['simulate_batch runs/s']:.0f} | {r['monte_carlo runs/s']:.0f} | "
        f"{r['monte_carlo runs/s'] * 150 / 1e6:.2f} | {r['ratio']:.2f} |"
        for r in rows
    ]
    md += [
        "",
        f"monte_carlo: median of 3 studies of {sizes[0]} runs each, after one that compiled its chunk "
        "(8 blocks of 256 runs per device); simulate_batch: median of 5 calls on 8192 given runs.",
        "",
        "## Peak resident memory (a fresh process per row; safe IC)",
        "",
        "| method | runs | peak RSS [MB] | seconds | mean J |",
        "|---|---|---|---|---|",
    ]
    md += [f"| {m['mode']} | {m['runs']} | {m['peak_rss_MB']:.0f} | {m['seconds']:.1f} | {m['mean J']:.2f} |" for m in memory]
    md += [
        "",
        "sweep: the first round's way (NumPy references, one sharded call, trajectories back).",
        "",
        f"## Processes and devices ({runs} runs of safe IC, compile excluded)",
        "",
        "| layout | runs/s | seconds |",
        "|---|---|---|",
    ]
    md += [f"| {p['layout']} | {p['runs/s']:.0f} | {p['seconds']:.1f} |" for p in procs]
    same = len({p["digest"] for p in procs}) == 1
    md += ["", f"The three layouts returned {'the same' if same else 'DIFFERENT'} per-run costs (sum {procs[0]['digest']:.10g})."]
    text = "\n".join(md) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_monte_carlo.md").write_text(text)
    (args.out / "bench_monte_carlo.json").write_text(
        json.dumps({"meta": meta, "throughput": rows, "memory": memory, "processes": procs}, indent=1)
    )


if __name__ == "__main__":
    main()
