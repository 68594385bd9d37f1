"""The experiment scripts run in --quick mode and write their files."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_reproduce_paper_quick(tmp_path):
    load("reproduce_paper").main(["--out", str(tmp_path), "--quick"])
    for name in ["table1.md", "table1.csv", "table2.md", "table2.csv", "design.json", "results.json", "sets.png"]:
        assert (tmp_path / name).stat().st_size > 0, name
    for name in ["fig3_sine", "fig4_step", "fig5_triangle", "signals_sine", "state_plane_step"]:
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    results = json.loads((tmp_path / "results.json").read_text())
    rows = {(r[0], r[1]): r for r in results["table1"]}
    # MPC with horizon 150 and a shrinking horizon is the full OCP optimum (DESIGN: 118.0 step)
    assert rows[("step", "MPC")][2] == pytest.approx(118.0, abs=0.1)
    # every safe controller: no violations, no infeasible steps
    for (_, name), row in rows.items():
        if "safe" in name:
            assert row[6] <= 1e-9 and row[7] == 0, row
    assert rows[("sine", "IC")][7] == 9  # the published IC leaves its domain on the sine
    assert design_facets(tmp_path) == (6, 22)


def design_facets(out):
    sets = json.loads((out / "design.json").read_text())["sets"]
    return sets["Omega_o (high gain)"]["facets"], sets["Omega_v (low gain)"]["facets"]


@pytest.mark.slow
def test_monte_carlo_quick(tmp_path):
    load("monte_carlo").main(["--out", str(tmp_path), "--quick", "--runs", "512", "--mpc", "4"])
    plants = json.loads((tmp_path / "monte_carlo.json").read_text())["plants"]
    rows = {r["controller"]: r for r in plants["paper example"]["mixed"]}
    assert rows["IC"]["runs"] == 512 and rows["MPC"]["runs"] == 4
    for plant in plants.values():
        for table in plant.values():
            for row in table:
                if "safe" in row["controller"] or row["controller"] == "MPC":
                    assert row["runs violating X or U"] == 0 and row["runs with infeasible steps"] == 0, row
    assert rows["IC"]["runs violating X or U"] > 0  # the published IC leaves X on these runs
    assert {r["controller"] for r in rows.values()} == {"IC", "IC safe", "MPC"}
    for name in ("hist_J_paper.png", "hist_ratio_paper.png", "monte_carlo.md", "runs_sample.npz"):
        assert (tmp_path / name).stat().st_size > 0
