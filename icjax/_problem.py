"""The constrained tracking problem, eqs. (1)-(4), and the paper's example, eqs. (44)-(46)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from ._lqr import check_lqr_design, check_tail
from ._polytope import Polytope

__all__ = ["TrackingProblem", "paper_problem", "PAPER_WEIGHTS"]


def _as_polytope(P, name: str, n: int, require_interior: bool = True) -> Polytope:
    if not isinstance(P, Polytope):
        raise ValueError(f"{name} must be an icjax.Polytope, got {type(P).__name__}")
    P = Polytope.from_arrays(P.F, P.g)
    if P.dim != n:
        raise ValueError(f"{name} lives in R^{P.dim}, expected R^{n}")
    return P.validate(name, require_interior=require_interior)


def disturbance_vertices(W: Polytope) -> np.ndarray:
    """The vertices of ``W``: by Qhull if ``W`` has an interior; for a flat box (some bounds
    equal, a disturbance that acts on some states only) its distinct corners."""
    _, radius = W.chebyshev_center()
    if radius > 1e-12:
        return W.vertices()
    box = W.box_bounds()
    if box is None:
        raise ValueError("W: a disturbance set without interior must be a box (rows +-e_i)")
    lower, upper = box
    corners = np.array(np.meshgrid(*[np.unique([lo, hi]) for lo, hi in zip(lower, upper)], indexing="ij"))
    return corners.reshape(W.dim, -1).T


@dataclasses.dataclass(frozen=True)
class TrackingProblem:
    """Plant ``x+ = A x + B u (+ w)``, constraints ``x in X``, ``u in U``, cost (1) with ``Q``, ``R``.

    ``horizon`` is the length ``N`` of the feedforward window (IC) and of the MPC horizon.
    ``tail`` is what the laws' feedforward (9)-(13) assumes of the reference past its end
    ``r_M``: ``"zero"`` (the paper's: ``r = 0`` and cost-to-go ``x'Px``, so the laws steer
    towards the origin over the last second or so) or ``"hold"`` (``r_k = r_M``: a vehicle that
    stays where the reference ends); see ``icjax._lqr``. The MPC's shrinking horizon ends at
    ``r_M`` either way.
    ``W`` (optional) is a polytope of additive disturbances ``w in W``: designs then use robust
    invariant sets and the safe variants keep ``X`` and ``U`` for every disturbance sequence in
    ``W``. All arrays are float64 NumPy (offline data); validated when built: shapes, ``Q``
    symmetric PSD, ``R`` symmetric PD, ``(A, B)`` stabilisable, ``X``/``U`` non-empty and
    bounded with non-empty interior, ``0`` in both (the LQR sets are built around 0), ``W``
    non-empty and bounded (flat only as a box).

    Examples
    --------
    A double integrator with ``|x_i| <= 5, 2`` and ``|u| <= 1``:

    >>> A, B = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.5], [1.0]])
    >>> X, U = icjax.Polytope.box([-5.0, -2.0], [5.0, 2.0]), icjax.Polytope.box([-1.0], [1.0])
    >>> problem = icjax.TrackingProblem(A, B, X, U, Q=np.eye(2), R=np.eye(1), horizon=30)
    >>> problem.n, problem.m, problem.horizon
    (2, 1, 30)

    Bad data raises a ``ValueError`` that names the argument:

    >>> icjax.TrackingProblem(A, B, X, U, Q=-np.eye(2), R=np.eye(1))
    Traceback (most recent call last):
        ...
    ValueError: Q must be positive semidefinite (smallest eigenvalue -1)
    """

    A: np.ndarray
    B: np.ndarray
    X: Polytope
    U: Polytope
    Q: np.ndarray
    R: np.ndarray
    horizon: int = 150
    W: Optional[Polytope] = None
    tail: str = "zero"

    def __post_init__(self):
        # shapes, Q PSD, R PD, (A, B) stabilisable and a stabilising DARE solution
        A, B, Q, R = check_lqr_design(self.A, self.B, self.Q, self.R)
        n = A.shape[0]
        m = B.shape[1]
        X = _as_polytope(self.X, "X", n)
        U = _as_polytope(self.U, "U", m)
        if not X.contains(np.zeros(n)) or not U.contains(np.zeros(m)):
            raise ValueError("X and U must contain the origin (the LQR invariant sets are built around it)")
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        check_tail(self.tail)
        W = None if self.W is None else _as_polytope(self.W, "W", n, require_interior=False)
        if W is not None:
            disturbance_vertices(W)  # a flat W must be a box
        for field, value in dict(A=A, B=B, Q=Q, R=R, X=X, U=U, horizon=int(self.horizon), W=W).items():
            object.__setattr__(self, field, value)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @classmethod
    def decoupled(cls, problems) -> "TrackingProblem":
        """The problems of independent axes as one, block by block (in the order given):
        ``A = diag(A_i)``, ``B = diag(B_i)``, ``Q = diag(Q_i)``, ``R = diag(R_i)``, ``X``, ``U``
        (and ``W``, where every part has one) the products; the horizons must be equal. Cost (1)
        and the constraints separate by axis, so its MPC optimum is the per-axis optima side by
        side."""
        import scipy.linalg

        problems = list(problems)
        if not problems or not all(isinstance(p, cls) for p in problems):
            raise ValueError("problems must be a non-empty sequence of icjax.TrackingProblem")
        horizons, tails = {p.horizon for p in problems}, {p.tail for p in problems}
        if len(horizons) != 1:
            raise ValueError(f"decoupled problems need one horizon, got {sorted(horizons)}")
        if len(tails) != 1:
            raise ValueError(f"decoupled problems need one tail, got {sorted(tails)}")
        Ws = [p.W for p in problems]
        if any(W is None for W in Ws) and not all(W is None for W in Ws):
            raise ValueError("decoupled problems: either every part has a disturbance set W or none has")
        diag = lambda name: scipy.linalg.block_diag(*[getattr(p, name) for p in problems])
        return cls(
            diag("A"),
            diag("B"),
            Polytope.product([p.X for p in problems]),
            Polytope.product([p.U for p in problems]),
            diag("Q"),
            diag("R"),
            horizon=horizons.pop(),
            W=None if Ws[0] is None else Polytope.product(Ws),
            tail=tails.pop(),
        )

    def with_horizon(self, horizon: int) -> "TrackingProblem":
        return dataclasses.replace(self, horizon=horizon)

    def with_disturbance(self, W: Optional[Polytope]) -> "TrackingProblem":
        """The same problem with the disturbance set ``W`` (None: nominal)."""
        return dataclasses.replace(self, W=W)


#: Controller weights of eq. (46): high gain (Q, R), low gain (Qv, Rv), eIC middle (Q, 10 R).
PAPER_WEIGHTS = {
    "high": (np.eye(2), np.eye(1)),
    "mid": (np.eye(2), 10.0 * np.eye(1)),
    "low": (np.diag([1e-2, 5.0**-2]), 10.0 * np.eye(1)),
}


def paper_problem(horizon: int = 150) -> TrackingProblem:
    """The example of Section V, eqs. (44)-(45), with ``Q = I2``, ``R = 1``.

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> problem.A, problem.B.ravel(), problem.horizon
    (array([[1., 1.],
           [0., 1.]]), array([1. , 0.3]), 150)
    """
    return TrackingProblem(
        A=np.array([[1.0, 1.0], [0.0, 1.0]]),
        B=np.array([[1.0], [0.3]]),
        X=Polytope.box([-10.0, -5.0], [10.0, 5.0]),
        U=Polytope.box([-1.0], [1.0]),
        Q=np.eye(2),
        R=np.eye(1),
        horizon=horizon,
    )
