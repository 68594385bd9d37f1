"""Smoke test of an installed icjax, without the repository: run it in a fresh virtual environment
that holds only the wheel (and its dependencies), from a directory outside the source tree::

    python3 -m venv /tmp/icjax-smoke && /tmp/icjax-smoke/bin/pip install dist/icjax-*.whl
    cd /tmp && /tmp/icjax-smoke/bin/python /path/to/tests/smoke_wheel.py

It designs the paper's IC, runs the 150-step closed loop on the sine reference (J must be the
301.8 of Table I, within 0.1 %), exports the controller to C and, where a C compiler ``cc`` is
found, compiles the exported closed loop under strict ISO C99 and checks that it prints the same
J. Not collected by pytest (the name does not start with ``test_``); ``.ci/run`` runs it.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import icjax  # noqa: E402

TABLE_I_SINE_IC = 301.8  # Table I (results/paper/table1.md): IC on the sine


def main() -> int:
    where = Path(icjax.__file__).resolve().parent
    here = Path(__file__).resolve().parents[1]
    if os.environ.get("ICJAX_SMOKE_ALLOW_SOURCE") != "1" and where.parent == here:
        raise SystemExit(f"icjax was imported from the source tree ({where}), not from an installed wheel")
    print(f"icjax {icjax.__version__} from {where}")
    assert (where / "py.typed").is_file(), "py.typed is missing from the installed package"

    problem = icjax.paper_problem()
    ic = icjax.design_ic(problem)
    r = icjax.references.sine(150)
    tr = icjax.simulate(ic, np.zeros(2), r)
    assert tr.x.shape == (151, 2) and tr.u.shape == (150, 1), (tr.x.shape, tr.u.shape)
    J = float(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R))
    print(f"IC on the sine: J = {J:.4f} (Table I: {TABLE_I_SINE_IC})")
    assert abs(J / TABLE_I_SINE_IC - 1) < 1e-3, f"J = {J}, expected {TABLE_I_SINE_IC} within 0.1%"
    assert float(np.max(np.abs(tr.u))) <= 1.0 + 1e-12, "an input left U"

    with tempfile.TemporaryDirectory() as tmp:
        out = icjax.export_c(ic, tmp, name="smoke_ctrl", reference=r)
        for key in ("header", "source", "example"):
            assert Path(out[key]).is_file() and Path(out[key]).stat().st_size > 0, f"export_c wrote no {key}"
        print(f"export_c: {Path(out['source']).name}, {out['data_bytes']} B of data, {out['operations']} operations per step")
        cc = shutil.which("cc")
        if cc is None:
            print("no C compiler (cc) on PATH: the compile step is skipped")
            return 0
        exe = Path(tmp) / "smoke_example"
        flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
        subprocess.run([cc, *flags, str(out["source"]), str(out["example"]), "-o", str(exe), "-lm"], check=True)
        printed = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
        match = re.search(r"J = ([0-9.eE+-]+)", printed)
        assert match, f"the C example printed no J: {printed!r}"
        J_c = float(match.group(1))
        print(f"C closed loop: {printed.strip()}")
        assert abs(J_c - J) <= 1e-5 * J, f"C J = {J_c} differs from JAX J = {J}"
    print("smoke test passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
