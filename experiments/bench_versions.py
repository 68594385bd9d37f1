"""Closed-loop throughput of two versions of icjax in one process: a git ref against the working tree.

    python experiments/bench_versions.py --ref ba248ed --out results [--repeats 12]

The old version's ``icjax/`` is extracted from git (``git archive``) as a package named
``icjax_old`` (the package uses relative imports only) and imported beside the working tree's
``icjax``. The two are then timed alternately in one process, call by call, so that the load
of a shared machine hits both alike (separate processes differed by up to 7% on the same code
here). Workload: ``simulate_batch`` of IC, eIC, safe IC and the saturated LQR on the paper's
example, batch 8192, 150 steps, float64 (IC also float32); only API that both versions have.
Prints and writes ``bench_versions.md``/``.json``: median M steps/s per version and the ratio.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def import_old(ref: str, folder: Path):
    """The ``icjax`` package of git ``ref``, imported as ``icjax_old``."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "icjax"], check=True, capture_output=True).stdout
    tarfile.open(fileobj=io.BytesIO(blob)).extractall(folder)
    (folder / "icjax").rename(folder / "icjax_old")
    spec = importlib.util.spec_from_file_location("icjax_old", folder / "icjax_old" / "__init__.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["icjax_old"] = module  # its relative imports resolve through the package name
    spec.loader.exec_module(module)
    return module


def workload(m, batch: int) -> dict:
    """Name -> a function that runs one batched closed loop of version ``m``."""
    p = m.paper_problem()
    ctrls = {
        "IC": m.design_ic(p),
        "eIC": m.design_eic(p),
        "IC safe": m.design_ic(p, safe=True),
        "LQR (saturated)": m.design_lqr(p),
    }
    refs, _ = m.references.random_references(np.random.default_rng(0), batch, N=150, domain=ctrls["IC"].omega_low)
    runs = {}
    for name, dtype in [(k, jnp.float64) for k in ctrls] + [("IC", jnp.float32)]:
        # the controller cast by hand: the old version computed in the controller's dtype
        c = jax.tree_util.tree_map(
            lambda a, dtype=dtype: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, ctrls[name]
        )
        x0, r = jnp.zeros((batch, 2), dtype), jnp.asarray(refs, dtype)
        runs[f"{name} {dtype.__name__}"] = lambda c=c, x0=x0, r=r: m.simulate_batch(c, x0, r).x.block_until_ready()
    return runs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", required=True, help="the git ref of the old version")
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--repeats", type=int, default=12, help="timed calls per version and configuration")
    ap.add_argument("--batch", type=int, default=8192)
    args = ap.parse_args(argv)
    import icjax  # the working tree's (installed editable, as the README's commands do)

    with tempfile.TemporaryDirectory() as tmp:
        versions = {"old": workload(import_old(args.ref, Path(tmp)), args.batch), "new": workload(icjax, args.batch)}
    times = {v: {k: [] for k in runs} for v, runs in versions.items()}
    for key in versions["new"]:
        for v in versions:
            versions[v][key]()  # compile
        for _ in range(args.repeats):  # alternate old / new call by call
            for v in versions:
                t0 = time.perf_counter()
                versions[v][key]()
                times[v][key].append(time.perf_counter() - t0)
    rate = {v: {k: args.batch * 150 / float(np.median(t)) for k, t in ts.items()} for v, ts in times.items()}
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    lines = [
        f"# Closed-loop throughput: {args.ref} (old) vs the working tree at {rev} (new), one process",
        "",
        f"Command: `python experiments/bench_versions.py --ref {args.ref}`; {os.cpu_count()} CPUs; "
        f"{time.strftime('%Y-%m-%d')}; batch {args.batch}, 150 steps, `simulate_batch`, median of {args.repeats} "
        "calls per version, old and new alternating call by call.",
        "",
        "| controller | old [M steps/s] | new [M steps/s] | new / old |",
        "|---|---|---|---|",
    ]
    for k in rate["old"]:
        lines.append(f"| {k} | {rate['old'][k] / 1e6:.2f} | {rate['new'][k] / 1e6:.2f} | {rate['new'][k] / rate['old'][k]:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_versions.md").write_text(text)
    (args.out / "bench_versions.json").write_text(json.dumps({"ref": args.ref, "head": rev, "seconds": times}, indent=2))


if __name__ == "__main__":
    main()
