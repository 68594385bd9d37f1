"""Throughput and latency of the JAX controllers on the paper's example (a benchmark, not a test).

    python experiments/bench_ic.py --out results [--quick]

Controller-steps per second of ``simulate_batch`` (IC, eIC, safe IC, saturated LQR) for batch
sizes 1, 64, 1024, 8192 (sine-family references, 150 steps), in float64 and float32, on one
JAX device and, in a second process, with the batch sharded by ``sweep`` over as many host
devices as there are cores; and the per-step latency of one trajectory (a jitted step called
from Python). Writes ``bench_ic.md`` and ``bench_ic.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

if "--devices" in sys.argv:  # must be set before JAX starts (child process only)
    k = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={k}"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import icjax  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_paper import machine, step_latency  # noqa: E402

BATCHES = (1, 64, 1024, 8192)


def throughput(ctrl, batch: int, dtype, seconds: float, sharded: bool, compiled_in: bool = False) -> float:
    """Median controller-steps/s over repeated calls of the jitted batched closed loop (the
    dtype of the inputs decides the dtype of the loop). ``compiled_in``: the controller is
    closed over, so its arrays are constants of the compiled loop (one compile per design)."""
    rng = np.random.default_rng(0)
    refs, _ = icjax.references.random_references(rng, batch, N=150, domain=ctrl.omega_low)
    x0j, refj = jnp.zeros((batch, 2), dtype), jnp.asarray(refs, dtype)
    devices = jax.devices()
    if sharded and batch % len(devices) == 0:  # what icjax.sweep does, inputs placed once (not timed)
        sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        x0j, refj = jax.device_put(x0j, sharding), jax.device_put(refj, sharding)
    if compiled_in:
        loop = jax.jit(lambda x0, r: icjax.simulate_batch(ctrl, x0, r).x)
        run = lambda: loop(x0j, refj)
    else:
        run = lambda: icjax.simulate_batch(ctrl, x0j, refj).x
    run().block_until_ready()  # compile
    times, t_end = [], time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < 3:
        t0 = time.perf_counter()
        run().block_until_ready()
        times.append(time.perf_counter() - t0)
    return batch * 150 / float(np.median(times))


def latency(ctrl, dtype) -> dict:
    """Per-step latency of one trajectory: a jitted ``icjax.step`` called from Python."""
    times = np.concatenate([step_latency(ctrl, icjax.references.sine(150), dtype) for _ in range(2)])
    return {"median_us": float(np.median(times) * 1e6), "max_us": float(np.max(times) * 1e6)}


def measure(quick: bool, sharded: bool) -> dict:
    problem = icjax.paper_problem()
    ctrls = {
        "IC": icjax.design_ic(problem),
        "eIC": icjax.design_eic(problem),
        "IC safe": icjax.design_ic(problem, safe=True),
        "LQR (saturated)": icjax.design_lqr(problem),
    }
    seconds = 0.3 if quick else 2.0
    batches = (1, 64) if quick else BATCHES
    rows = []
    configs = [(name, dtype, False) for name in ctrls for dtype in (jnp.float64, jnp.float32)]
    configs += [("IC", jnp.float64, True), ("eIC", jnp.float64, True)]
    for name, dtype, compiled_in in configs:
        ctrl = ctrls[name]
        if quick and (dtype == jnp.float32 or compiled_in) and name != "IC":
            continue
        label = name + (" (compiled in)" if compiled_in else "")
        row = {"controller": label, "dtype": dtype.__name__, "devices": len(jax.devices())}
        for b in batches:
            row[f"batch {b}"] = throughput(ctrl, b, dtype, seconds, sharded, compiled_in)
        if not sharded and not compiled_in:
            row.update({f"latency {k}": v for k, v in latency(ctrl, dtype).items()})
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows}


def to_markdown(rows, meta) -> str:
    batch_keys = [k for k in rows[0] if k.startswith("batch")]
    header = ["controller", "dtype", "devices"] + [f"{k} [M steps/s]" for k in batch_keys] + ["step latency median / max [us]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lat = f"{r['latency median_us']:.0f} / {r['latency max_us']:.0f}" if "latency median_us" in r else "-"
        cells = [r["controller"], r["dtype"], str(r["devices"])] + [f"{r[k] / 1e6:.2f}" for k in batch_keys] + [lat]
        lines.append("| " + " | ".join(cells) + " |")
    head = (
        f"# bench_ic: JAX controllers on the paper's example\n\n"
        f"Command: `{meta['command']}`  \nMachine: {meta['machine']['platform']}, {meta['machine']['cpus']} CPUs, "
        f"JAX {meta['machine']['jax']}  \nDate: {meta['machine']['date']}\n\n"
        "Controller-steps per second of `simulate_batch` (devices = 1) or `sweep` (batch sharded over "
        "host devices), 150-step closed loops of random sine/step/triangle references, median of repeated "
        "calls, compile excluded. The controller is an argument of the compiled loop (one compile serves "
        "every design of its sizes), except in the '(compiled in)' rows, where it is closed over "
        "(`jax.jit(lambda x0, r: icjax.simulate_batch(ctrl, x0, r))`: its numbers become constants). "
        "Latency: one jitted `icjax.step` called from Python, controller closed over.\n\n"
    )
    return head + "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--devices", type=int, default=None, help=argparse.SUPPRESS)  # child process
    args = ap.parse_args(argv)
    if args.devices:
        print("CHILD " + json.dumps(measure(args.quick, sharded=True)))
        return
    single = measure(args.quick, sharded=False)["rows"]
    cores = os.cpu_count() or 1
    multi = []
    if cores > 1:
        cmd = [sys.executable, __file__, "--devices", str(cores)] + (["--quick"] if args.quick else [])
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        multi = json.loads(res.stdout.split("CHILD ", 1)[1])["rows"]
    meta = {"command": " ".join(["python", *sys.argv]), "machine": machine()}
    args.out.mkdir(parents=True, exist_ok=True)
    rows = single + multi
    (args.out / "bench_ic.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = to_markdown(rows, meta)
    (args.out / "bench_ic.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
