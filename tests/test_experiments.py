"""The experiment scripts run in --quick mode and write their files."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_reproduce_paper_quick(tmp_path):
    load("reproduce_paper").main(
        ["--out", str(tmp_path), "--quick", "--repeats", "1", "--budget", "0.1"]
    )  # Table II: one run each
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


def test_crazyflie_study_is_a_value():
    """The script's settings are one immutable value per design model, no module state."""
    from icjax import quadrotor as q

    cf = load("crazyflie")
    for name in ("MODEL", "PLANT", "OUTPUT", "MARGIN", "NXA", "configure"):
        assert not hasattr(cf, name), name
    rate, di = cf.study_of("rate"), cf.study_of(q.DOUBLE_INTEGRATOR_MODEL)
    assert rate.model is q.RATE_MODEL and rate.output is q.rate_output and rate.margin == 0.05 and rate.fit_filtered
    assert di.model is q.DOUBLE_INTEGRATOR_MODEL and di.output is q.output and di.margin == 0.0 and not di.fit_filtered
    assert dict(rate.meta) == {"rate_limit": q.RATE_LIMIT} and dict(di.meta) == {}
    with pytest.raises(AttributeError):
        rate.margin = 0.0
    r = np.zeros((5, 4))
    assert cf.coords(rate, r).shape == (5, 6) and cf.coords(di, r).shape == (5, 4)
    assert cf.start_state(rate, q.hover_state()).shape == (9,) and cf.start_state(di, q.hover_state()).shape == (7,)


@pytest.mark.slow
def test_mismatch_box_returns_what_it_fitted():
    """mismatch_box(errors=True): W, its half-widths, the peaks and the errors they came from."""
    import icjax
    from icjax import quadrotor as q
    from icjax.disturbances import fit_box

    ctrl = q.designs(20, kinds=("lqr",), safe=False, robust=False, model="double_integrator")["lqr"].controller
    family = icjax.references.waypoint_family(M=50, x0="plant", gusts=True, hold=(0.1, 0.1), limits=(3.0, 2.0))
    fit = q.mismatch_box({"lqr": ctrl}, family, 4, key=3, model="double_integrator", errors=True)
    assert isinstance(fit, q.MismatchFit) and fit.errors["lqr"].shape == (4, 50, 4)
    np.testing.assert_array_equal(fit.peaks["lqr"], np.max(np.abs(fit.errors["lqr"]), axis=(0, 1)))
    for i, axis in enumerate(q.AXES):
        half = fit_box(fit.peaks["lqr"][None, 2 * i : 2 * i + 2], margin=1.5, extra=q.gust_half_widths()).box_bounds()[1]
        np.testing.assert_array_equal(fit.half_widths[axis], half)
        np.testing.assert_allclose(fit.W[axis].box_bounds()[1], half, rtol=1e-12)
    with pytest.raises(ValueError, match="design model"):
        q.mismatch_box([ctrl], family, 1, model="rate")  # a double integrator's controller is refused
    # the same fit from the errors alone (what a user with logs calls): the same W
    again = q.fit_W(fit.errors, margin=1.5, gust_bound=1.0, model="double_integrator")
    for axis in q.AXES:
        np.testing.assert_array_equal(again.half_widths[axis], fit.half_widths[axis])


def test_W_from_logged_runs_and_transitions():
    """`logged_mismatch` on data a user would log (here made by the rate model's own linear plant
    under known bounded disturbances on (p, v), the command exact) returns those disturbances,
    as runs and as shuffled transitions; `fit_W` with margin 1 gives their largest |w| per axis,
    flat on the command. Bad shapes and NaN name the argument."""
    from icjax import quadrotor as q

    model = q.design_model("rate")
    A, B = np.kron(np.eye(2), model.A), np.kron(np.eye(2), model.B)
    rng = np.random.default_rng(5)
    runs, M = 3, 40
    h = np.array([1e-4, 0.01, 0.0, 2e-4, 0.02, 0.0])
    w = rng.uniform(-1.0, 1.0, size=(runs, M, 6)) * h
    u = rng.uniform(-0.3, 0.3, size=(runs, M, 2))
    x = np.zeros((runs, M + 1, 6))
    x[:, 0] = rng.normal(size=(runs, 6)) * 0.1
    for k in range(M):
        x[:, k + 1] = x[:, k] @ A.T + u[:, k] @ B.T + w[:, k]
    e = q.logged_mismatch(x, u, model=model)
    np.testing.assert_allclose(e, w, atol=1e-13)
    order = rng.permutation(runs * M)
    flat = lambda a: a.reshape(runs * M, -1)[order]  # noqa: E731
    np.testing.assert_allclose(q.logged_mismatch(flat(x[:, :-1]), flat(u), flat(x[:, 1:])), flat(w), atol=1e-13)
    fit = q.fit_W(e, margin=1.0)
    top = np.max(np.abs(w), axis=(0, 1))
    for i, axis in enumerate(q.AXES):
        np.testing.assert_allclose(fit.half_widths[axis], top[3 * i : 3 * i + 2], rtol=1e-9)
        lo, hi = fit.W[axis].box_bounds()
        np.testing.assert_allclose(hi, np.r_[top[3 * i : 3 * i + 2], 0.0], rtol=1e-9, atol=1e-15)
        assert np.all(top[3 * i : 3 * i + 2] <= h[3 * i : 3 * i + 2])
    assert set(fit.peaks) == {"logs"}
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 6\)"):
        q.logged_mismatch(x[..., :4], u)
    with pytest.raises(ValueError, match="u contains NaN"):
        q.logged_mismatch(x, np.where(u > 0.29, np.nan, u))
    with pytest.raises(ValueError, match="transitions"):
        q.logged_mismatch(flat(x[:, :-1]), flat(u), flat(x[:, 1:])[:-1])
    with pytest.raises(ValueError, match=r"errors\['logs'\]"):
        q.fit_W(e[..., :4])


@pytest.mark.slow
def test_vehicle_statistics_equal_the_runs_recomputed():
    """q.vehicle_statistics inside monte_carlo: W's exit, the roll and the pivots of each run
    equal those recomputed from the run simulated alone; a W too small is left on every run."""
    import jax

    import icjax
    from icjax import quadrotor as q
    from icjax.disturbances import outside, prediction_errors

    model = q.DOUBLE_INTEGRATOR_MODEL
    ctrl = q.designs(20, kinds=("lqr",), safe=False, robust=False, model=model)["lqr"].controller
    family = icjax.references.waypoint_family(M=50, x0="plant", gusts=True, hold=(0.1, 0.1), limits=(3.0, 2.0))
    plant, output = q.loop_of(model)
    tiny = {a: icjax.Polytope.box(-1e-9 * np.ones(2), 1e-9 * np.ones(2)) for a in q.AXES}
    default, small = q.vehicle_statistics(model=model), q.vehicle_statistics(tiny, model)
    hooks = {**default, "W tiny": small["W"]}  # one study for both: one compiled loop
    res = icjax.monte_carlo(ctrl, family, 6, key=2, chunk=256, plant=plant, output=output, summaries=hooks, progress=False)
    for name, W in (("W", q.disturbance_sets(model=model)), ("W tiny", tiny)):
        Wp = icjax.Polytope.product([icjax.Polytope.box(-W[a].box_bounds()[1][:2], W[a].box_bounds()[1][:2]) for a in q.AXES])
        for i in (0, 5):
            x0, r, w = family(jax.random.fold_in(jax.random.key(2), i))
            tr = icjax.simulate(ctrl, x0, r, w=w, plant=plant, output=output)
            e = prediction_errors(np.asarray(tr.x), np.asarray(tr.u), np.asarray(ctrl.A), np.asarray(ctrl.B))
            v, n = outside(e[None][..., model.pv_index()], Wp)
            np.testing.assert_allclose(res.extra[name][i], [float(v[0]), float(n[0])], rtol=1e-9, atol=1e-15)
            np.testing.assert_allclose(res.extra["roll"][i], np.degrees(np.max(np.abs(np.asarray(tr.plant_x)[:, 2]))), rtol=1e-12)
    assert np.all(res.extra["pivots"] == 0)  # the LQR solves no LP
    assert np.all(res.extra["W tiny"][:, 0] > 0) and np.all(res.extra["W tiny"][:, 1] > 0)  # the tiny W is left on every run
    with pytest.raises(ValueError, match="W must have the axes"):
        q.vehicle_statistics({"lateral": tiny["lateral"]}, model)


@pytest.mark.slow
def test_crazyflie_quick(tmp_path):
    """The vehicle study end to end on the rate model (the one that flies), its saturated LQR and
    the MPC at N = 100 on a few runs: every section writes its files, the robust safe LQR keeps X
    on the vehicle with the mismatch inside W, and the report's table has every controller."""
    cf = load("crazyflie")
    cf.main(
        ["--out", str(tmp_path), "--quick", "--model", "rate", "--kinds", "lqr"]
        + ["--runs", "16", "--runs-others", "8", "--mpc", "1", "--mpc-long", "1", "--sizing-runs", "4"]
        + ["--sweep-runs", "8", "--bench-batch", "16", "--horizons", "100", "--previews", "50"]
    )
    for name in ("designs.json", "sizing.json", "scenarios.json", "compute.json", "monte_carlo.json", "preview.json"):
        assert json.loads((tmp_path / name).read_text()), name
    for name in ("mismatch.png", "path_yz.png", "signals_step.png", "signals_eight.png", "hist_J.png", "preview.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert not (tmp_path / "eic.json").exists()  # no eIC in the run
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["meta"]["kinds"] == ["lqr"] and results["meta"]["model"] == "rate"
    mc = results["monte_carlo"]
    assert set(mc) == {"LQR nominal", "LQR safe", "LQR robust safe", "MPC N=100", "MPC tightened N=100"}
    robust = mc["LQR robust safe"]
    assert robust["runs"] == 16 and robust["runs violating X or U"] == 0 and robust["runs with e outside W"] == 0, robust
    assert mc["LQR safe"]["runs"] == 8 and mc["MPC N=100"]["runs"] == 1
    assert results["sizing"]["covered"] == {"lateral": True, "vertical": True}  # W covers the fitted mismatch
    scenarios = {n for c in ("step", "figure-eight") for n in mc if f"{c}|{n}" in results["scenarios"]}
    assert scenarios == set(mc) - {"MPC tightened N=100"}, scenarios  # --quick: the nominal MPC only
    assert results["preview"]["N"] == [50] and len(results["preview"]["J"]["LQR robust safe"]) == 1
    report = (tmp_path / "crazyflie.md").read_text()
    for name in mc:
        assert f"| {name} |" in report, name


@pytest.mark.slow
def test_W_margin_agrees_with_the_designs():
    """`W_margin` of the double integrator's committed W: every gain admits it (s* >= 1, as the
    committed robust designs exist), and W grown past the largest s* is refused by the designs
    with the library's "W is too large"."""
    import icjax
    from icjax import quadrotor as q

    margin = q.W_margin(model="double_integrator", rel_tol=0.25)
    assert set(margin) == set(q.AXES) and all(set(m) == {"low", "mid", "high"} for m in margin.values())
    assert all(s >= 1.0 for m in margin.values() for s in m.values()), margin  # s = 1 is admitted: W itself
    grow = 1.3 * max(s for m in margin.values() for s in m.values())
    W = {a: icjax.Polytope(P.F, grow * np.asarray(P.g)) for a, P in q.disturbance_sets(model="double_integrator").items()}
    with pytest.raises(ValueError, match="W is too large"):
        q.designs(50, kinds=("lqr",), W=W, model="double_integrator")


@pytest.mark.slow
def test_mismatch_of_a_vehicle_with_its_own_state_layout():
    """`mismatch_box(plant=, output=)` on a user's vehicle whose state is laid out its own way
    ``(a_y, a_z, y, v_y, z, v_z, lag)``: exactly the rate model plus a known bias of 1e-3 m/s a
    step on v_y (and a decaying extra state the controller never sees). The errors are the bias
    on v_y and zero elsewhere (the gusts taken out exactly), and W covers it with the margin."""
    import jax.numpy as jnp

    import icjax
    from icjax import quadrotor as q

    model = q.design_model("rate")
    A, B = np.kron(np.eye(2), model.A), np.kron(np.eye(2), model.B)
    G = np.kron(np.eye(2), model.gust)
    bias = np.array([0.0, 1e-3, 0.0, 0.0, 0.0, 0.0])
    mine = np.array([2, 3, 0, 4, 5, 1])  # controller coordinate i is my state mine[i]

    def output(x):
        return x[..., mine]

    def plant(x, u, w):
        y = output(x) @ A.T + u @ B.T + w @ G.T + bias
        return jnp.concatenate([y[..., [2, 5, 0, 1, 3, 4]], 0.9 * x[..., 6:]], axis=-1)

    family = q.rate_family(icjax.references.waypoint_family(M=40, x0="plant", gusts=True, hold=(0.1, 0.1), limits=(3.0, 2.0)))

    def my_family(key):
        x9, r, w = family(key)  # the library's rate-plant state (y, z, phi, v_y, v_z, omega, i_phi, a_y, a_z)
        return jnp.concatenate([x9[..., [7, 8, 0, 3, 1, 4]], jnp.ones(1)]), r, w

    ctrl = q.designs(40, kinds=("lqr",), safe=False, robust=False, model="rate")["lqr"].controller
    fit = q.mismatch_box({"lqr": ctrl}, my_family, 3, key=1, margin=1.5, gust_bound=None, plant=plant, output=output, errors=True)
    e = fit.errors["lqr"]
    assert e.shape == (3, 40, 6)
    np.testing.assert_allclose(e, np.broadcast_to(bias, e.shape), atol=1e-12)
    np.testing.assert_allclose(fit.half_widths["lateral"], [0.0, 1.5e-3], atol=1e-12)
    with pytest.raises(ValueError, match="output is given without plant"):
        q.mismatch(ctrl, my_family, 1, output=output)
