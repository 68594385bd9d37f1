"""Example plants beyond the paper's (`icjax.paper_problem`), as the tests, the experiments and
the guide use them: random plants of any size (``random_plant(3, 1, 1)`` is "the 3-D plant"),
chains of integrators, a pair of design weights for them, feasible MPC set-ups, and random
``(x, r)`` around a set for checking an interpolation LP against a reference solver.

Examples
--------
>>> p = icjax.examples.integrator_chain(3)
>>> (p.n, p.m, p.horizon)
(3, 1, 30)
>>> high, low = icjax.examples.weights(p)
>>> ic = icjax.design_ic(p, high=high, low=low)
"""

import numpy as np

from ._polytope import Polytope
from ._problem import TrackingProblem
from .mpc import MPC
from .references import random_references

__all__ = ["random_plant", "integrator_chain", "weights", "mpc_runs", "states_and_references"]


def random_plant(n: int, m: int = 1, seed: int = 0) -> TrackingProblem:
    """A random, slightly unstable plant (spectral radius 1.02), boxes on x and u."""
    rng = np.random.default_rng(seed)
    A = 0.9 * np.eye(n) + 0.2 * rng.standard_normal((n, n))
    A /= max(abs(np.linalg.eigvals(A))) / 1.02
    B = rng.standard_normal((n, m))
    return TrackingProblem(
        A=A,
        B=B,
        X=Polytope.box(-5.0 * np.ones(n), 5.0 * np.ones(n)),
        U=Polytope.box(-np.ones(m), np.ones(m)),
        Q=np.eye(n),
        R=np.eye(m),
        horizon=30,
    )


def weights(problem: TrackingProblem):
    """High-gain ``(Q, R)`` and a low-gain pair that enlarges the invariant set."""
    n, m = problem.n, problem.m
    return (np.eye(n), 0.1 * np.eye(m)), (0.1 * np.eye(n), 10.0 * np.eye(m))


def integrator_chain(order: int, dt: float = 1.0) -> TrackingProblem:
    """``x_i+ = x_i + dt x_{i+1}``, ``x_n+ = x_n + dt u``: a chain of ``order`` discrete integrators
    (``dt = 1``: ``x+ = (I + N) x + e_n u``), ``|x_i| <= 5``, ``|u| <= 1``, ``Q = I``, ``R = 1``
    (natural low-gain weights ``(I, 10)`` do not nest)."""
    A = np.eye(order) + dt * np.eye(order, k=1)
    B = np.zeros((order, 1))
    B[-1] = dt
    box = Polytope.box(-5.0 * np.ones(order), 5.0 * np.ones(order))
    return TrackingProblem(A, B, box, Polytope.box([-1.0], [1.0]), np.eye(order), np.eye(1), horizon=30)


def mpc_runs(problem: TrackingProblem, count: int, M: int, seed: int = 0, mpc=None, max_tries: int = 20):
    """``count`` closed-loop set-ups ``(x0s (count, n), references (count, M+1, n))`` for MPC tests:
    references along the first state (the paper's shapes, scaled into ``0.7 X``), starts with
    ``|x_i| <= 2 (0.3)^i`` (position, then smaller higher derivatives), kept only where the first
    QP of ``mpc`` (default: quadprog on the condensed form) is feasible."""
    rng = np.random.default_rng(seed)
    mpc = mpc or MPC(problem, solver="quadprog", formulation="condensed")
    n = problem.n
    inner = Polytope(problem.X.F, 0.7 * problem.X.g)
    x0s, refs = [], []
    for _ in range(max_tries):
        cand, _ = random_references(
            rng, 2 * count, N=M, domain=inner, direction=np.eye(n)[0], amplitude=(0.5, 4.0), level=(-2.0, 2.0)
        )
        for r in cand:
            x0 = rng.uniform(-1.0, 1.0, n) * 2.0 * 0.3 ** np.arange(n)
            if mpc.solve_qp(x0, r, 0)[1].ok:
                x0s.append(x0)
                refs.append(r)
            if len(x0s) == count:
                return np.array(x0s), np.array(refs)
    raise RuntimeError(f"only {len(x0s)} of {count} feasible starts found")


def states_and_references(vertices, count: int, seed: int = 0):
    """``(x, r)``, ``count`` of each, around the polytope of ``vertices (V, n)``: half the states
    inside (sparse Dirichlet mixtures of the vertices, scaled by U(0.3, 1)), half in the box 1.2x
    its bounding box (many outside), the references inside (mixtures scaled by U(0, 1)). Seen
    from an interpolation LP (``x`` against ``c Omega_v + (1 - c)(Omega_o + r)``, ``vertices``
    those of ``Omega_v``) both the feasible and the infeasible cases come up, and ``c`` spans
    ``[0, 1]``."""
    V = np.asarray(vertices, dtype=float)
    rng = np.random.default_rng(seed)
    half = count // 2
    inside = rng.dirichlet(np.ones(len(V)) * 0.3, half) @ V * rng.uniform(0.3, 1.0, (half, 1))
    box = rng.uniform(1.2 * V.min(axis=0), 1.2 * V.max(axis=0), (count - half, V.shape[1]))
    r = rng.dirichlet(np.ones(len(V)) * 0.3, count) @ V * rng.uniform(0.0, 1.0, (count, 1))
    return np.vstack([inside, box]), r
