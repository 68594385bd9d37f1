"""Small test plants other than the paper's example (n = 3, 4; one or two inputs)."""

import numpy as np

import icjax


def random_plant(n: int, m: int = 1, seed: int = 0) -> icjax.TrackingProblem:
    """A random, slightly unstable plant (spectral radius 1.02), boxes on x and u."""
    rng = np.random.default_rng(seed)
    A = 0.9 * np.eye(n) + 0.2 * rng.standard_normal((n, n))
    A /= max(abs(np.linalg.eigvals(A))) / 1.02
    B = rng.standard_normal((n, m))
    return icjax.TrackingProblem(
        A=A,
        B=B,
        X=icjax.Polytope.box(-5.0 * np.ones(n), 5.0 * np.ones(n)),
        U=icjax.Polytope.box(-np.ones(m), np.ones(m)),
        Q=np.eye(n),
        R=np.eye(m),
        horizon=30,
    )


def weights(problem: icjax.TrackingProblem):
    """High-gain ``(Q, R)`` and a low-gain pair that enlarges the invariant set."""
    n, m = problem.n, problem.m
    return (np.eye(n), 0.1 * np.eye(m)), (0.1 * np.eye(n), 10.0 * np.eye(m))


def integrator_chain(order: int) -> icjax.TrackingProblem:
    """``x+ = (I + N) x + e_n u``: a chain of ``order`` discrete integrators, ``|x_i| <= 5``,
    ``|u| <= 1``, ``Q = I``, ``R = 1`` (natural low-gain weights ``(I, 10)`` do not nest)."""
    A = np.eye(order) + np.eye(order, k=1)
    B = np.zeros((order, 1))
    B[-1] = 1.0
    box = icjax.Polytope.box(-5.0 * np.ones(order), 5.0 * np.ones(order))
    return icjax.TrackingProblem(A, B, box, icjax.Polytope.box([-1.0], [1.0]), np.eye(order), np.eye(1), horizon=30)
