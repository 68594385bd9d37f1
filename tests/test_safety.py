"""Safe variants: zero constraint violations and zero infeasible steps, unsafe counts beside.

The filter projects each input onto S(x) = {u in U : A x + B u in Omega_v}; the proof is in
the docstring of ``icjax._safety``. Here it is checked on 10^3 random references and random
initial states in Omega_v (a third of them at 0.98 x a vertex), for the paper's 2-D plant, a
3-D plant and a plant with two inputs. The unsafe controllers' counts are printed beside.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers

import icjax
from icjax._safety import apply_filter
from icjax.examples import random_plant, weights

COUNT = 1000


def designs():
    p = icjax.paper_problem()
    yield "2d", p, {}, np.array([1.0, 0.0])
    for name, (n, m, seed) in (("3d", (3, 1, 1)), ("2-inputs", (3, 2, 1))):
        q = random_plant(n, m, seed)
        hi, lo = weights(q)
        yield name, q, dict(high=hi, low=lo), np.ones(n) / np.sqrt(n)


def random_starts(rng, omega, count):
    V = omega.vertices()
    third = count // 3
    at_vertex = 0.98 * V[rng.integers(0, len(V), third)]
    inside = rng.dirichlet(np.ones(len(V)) * 0.5, count - third) @ V * rng.uniform(0.0, 0.98, (count - third, 1))
    return np.vstack([at_vertex, inside])


def violations(problem, tr):
    x, u = np.asarray(tr.x), np.asarray(tr.u)
    bad_x = np.any(problem.X.violation(x) > 1e-9, axis=-1)
    bad_u = np.any(problem.U.violation(u) > 1e-9, axis=-1)
    return int(np.sum(bad_x | bad_u))


@pytest.mark.slow
@pytest.mark.parametrize("case", list(designs()), ids=lambda c: c[0])
def test_safe_controllers_never_violate(case, capsys):
    name, problem, kw, direction = case
    rng = np.random.default_rng(0)
    controllers = {
        "IC": lambda safe: icjax.design_ic(problem, safe=safe, **kw),
        "LQR": lambda safe: icjax.design_lqr(problem, low=kw.get("low"), safe=safe),
    }
    if name == "2d":
        controllers["eIC"] = lambda safe: icjax.design_eic(problem, safe=safe)
    omega = controllers["IC"](False).omega_low
    size = np.max(np.abs(omega.vertices()) @ np.abs(direction))  # extent of Omega_v along direction
    refs, _ = icjax.references.random_references(
        rng, COUNT, N=60, domain=omega, direction=direction, amplitude=(0.3 * size, size), level=(-0.5 * size, 0.5 * size)
    )
    x0 = random_starts(rng, omega, COUNT)
    report = []
    for label, design in controllers.items():
        for safe in (False, True):
            tr = icjax.simulate_batch(design(safe), x0, refs)
            v = violations(problem, tr)
            inf = int(np.sum(np.any(np.asarray(tr.infeasible | tr.empty), axis=-1)))
            report.append(f"{name} {label}{' safe' if safe else ''}: {v} runs violate, {inf} runs infeasible")
            if safe:
                assert v == 0 and inf == 0, report[-1]
                assert np.all(np.asarray(omega.violation(np.asarray(tr.x))) <= 1e-9)
                assert np.asarray(tr.filtered).sum() > 0  # the filter really acted on these runs
            else:
                assert v > 0, f"the test is vacuous: the published {label} never violates here ({report[-1]})"
    with capsys.disabled():
        print("\n" + "\n".join(report))


@pytest.mark.slow
def test_safe_controllers_hold_the_constraints_in_float32():
    """Boundary starts in float32 (x64 is on in the tests: the dtype of x0 decides): the safe
    variants stay in X up to float32 rounding, the published ones leave it. Every kind computes
    in the dtype of the state (the float64 controller cast once): float32 in, a float32 loop
    (simulate_batch; for the safe kinds also simulate and a jitted step), float64 in, a float64
    one; J agrees to 1e-3."""
    problem = icjax.paper_problem()
    rng = np.random.default_rng(5)
    omega = icjax.design_ic(problem).omega_low
    V = omega.vertices()
    x0 = (0.98 * V[rng.integers(0, len(V), 1000)]).astype(np.float32)
    refs, _ = icjax.references.random_references(rng, 1000, N=60, domain=omega)
    refs = refs.astype(np.float32)
    sine = icjax.references.sine(150)
    for design in (icjax.design_ic, icjax.design_eic, icjax.design_lqr):
        for safe in (False, True):
            ctrl = design(problem, safe=safe)
            tr = icjax.simulate_batch(ctrl, x0, refs)
            assert tr.x.dtype == tr.u.dtype == tr.c.dtype == np.float32
            if safe:  # the dtype rule of every kind (the published and safe laws share their step code)
                tr32 = icjax.simulate(ctrl, np.zeros(2, np.float32), sine.astype(np.float32))
                tr64 = icjax.simulate(ctrl, np.zeros(2), sine)
                assert tr32.x.dtype == tr32.u.dtype == np.float32 and tr64.x.dtype == np.float64
                J32, J64 = (float(icjax.tracking_cost(t.x, t.u, sine, problem.Q, problem.R)) for t in (tr32, tr64))
                assert J32 == pytest.approx(J64, rel=1e-3), design.__name__
                state = icjax.init(ctrl, sine.astype(np.float32))
                u, state, _ = jax.jit(icjax.step)(ctrl, state, jnp.zeros(2, jnp.float32))
                assert u.dtype == jnp.float32 and int(state.k) == 1
            worst = float(np.max(problem.X.violation(np.asarray(tr.x, float))))
            outside = float(np.max(omega.violation(np.asarray(tr.x, float))))
            if safe:
                assert worst <= 1e-4 and outside <= 1e-4, (design.__name__, worst, outside)
            else:
                assert worst > 1e-2, design.__name__


@pytest.mark.slow
def test_filter_projection_matches_a_qp_solver():
    """For m = 2 the active-set enumeration equals the Euclidean projection by a QP solver."""
    problem = random_plant(3, 2, 1)
    hi, lo = weights(problem)
    ctrl = icjax.design_ic(problem, high=hi, low=lo, safe=True)
    f = ctrl.safety
    rng = np.random.default_rng(1)
    V = ctrl.omega_low.vertices()
    checked = moved = 0
    for _ in range(300):
        x = rng.dirichlet(np.ones(len(V))) @ V * rng.uniform(0.5, 1.0)
        u = rng.uniform(-2.0, 2.0, 2)
        out = apply_filter(f, jnp.asarray(x), jnp.asarray(u))
        G, h = np.asarray(f.G), np.asarray(f.h0) - np.asarray(f.H) @ x
        ref = qpsolvers.solve_qp(np.eye(2), -u, G, h, solver="quadprog")
        assert ref is not None and not bool(out.empty)
        np.testing.assert_allclose(np.asarray(out.u), ref, atol=1e-8)
        checked += 1
        moved += bool(out.changed)
    assert checked == 300 and moved > 30


def test_filter_interval_matches_a_qp_solver_single_input():
    ctrl = icjax.design_ic(icjax.paper_problem(), safe=True)
    f = ctrl.safety
    rng = np.random.default_rng(2)
    V = ctrl.omega_low.vertices()
    for _ in range(200):
        x = rng.dirichlet(np.ones(len(V))) @ V * rng.uniform(0.5, 1.0)
        u = rng.uniform(-2.0, 2.0, 1)
        out = apply_filter(f, jnp.asarray(x), jnp.asarray(u))
        G, h = np.asarray(f.G), np.asarray(f.h0) - np.asarray(f.H) @ x
        ref = qpsolvers.solve_qp(np.eye(1), -u, G, h, solver="quadprog")
        np.testing.assert_allclose(np.asarray(out.u), ref, atol=1e-8)


def test_filter_flags_an_empty_set():
    ctrl = icjax.design_ic(icjax.paper_problem(), safe=True)
    out = apply_filter(ctrl.safety, jnp.array([9.9, 4.9]), jnp.array([0.0]))
    assert bool(out.empty)
