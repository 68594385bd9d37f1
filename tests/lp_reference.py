"""Feasibility of the interpolation LP decided with a margin, by HiGHS.

A start exactly on a facet of the domain (the tests' boundary samples) is feasible in exact
arithmetic, but after rounding it lies within about 1e-13 of the boundary on either side, and
two solvers with different tolerances may then disagree without either being wrong. So the
tests let two answers differ only where feasibility is decided by at most ``BAND``: the LP's
feasibility margin

    t* = min over (z, c in [0, 1]) of  max_i (a_i' (z, c) - b_i) / ||a_i||

(the largest scaled violation of the best point; t* <= 0 iff feasible) is computed by HiGHS.
Inside the band either answer is accepted, and a solution the solver under test returns there
must still satisfy the constraints to the tests' 1e-9 (checked by the callers). The margin is
computed only where the two solvers disagree (it decides whether they may).
"""

import numpy as np
from scipy.optimize import linprog

BAND = 1e-9


def pair_lp_margin(outer, inner, x, outer_offset, inner_offset) -> float:
    """``t*`` of LP (24)-(27) generalised to offsets (the constraints of ``solve_pair_lp``)."""
    F_out, g_out = np.asarray(outer.F), np.asarray(outer.g)
    F_in, g_in = np.asarray(inner.F), np.asarray(inner.g)
    n = x.size
    A = np.vstack(
        [
            np.hstack([F_out, -(g_out + F_out @ outer_offset)[:, None]]),
            np.hstack([-F_in, (g_in + F_in @ inner_offset)[:, None]]),
        ]
    )
    b = np.r_[np.zeros(len(g_out)), g_in + F_in @ inner_offset - F_in @ x]
    norms = np.linalg.norm(A, axis=1)
    res = linprog(
        np.r_[np.zeros(n + 1), 1.0],
        A_ub=np.hstack([A, -norms[:, None]]),
        b_ub=b,
        bounds=[(None, None)] * n + [(0.0, 1.0), (None, None)],
        method="highs",
    )
    assert res.status == 0, res.message  # always feasible (t is free) and bounded (c in [0, 1])
    return float(res.fun)


def agrees(feasible: bool, ref, outer, inner, x, outer_offset, inner_offset) -> bool:
    """Whether a solver's feasibility answer ``feasible`` agrees with HiGHS's (``ref``: its
    solution, None when infeasible) where it matters: equal answers agree; different ones only
    when the margin is inside ``BAND`` (the start is on the domain's boundary to rounding)."""
    if feasible == (ref is not None):
        return True
    return abs(pair_lp_margin(outer, inner, x, outer_offset, inner_offset)) <= BAND
