"""IC and eIC with their interpolation LPs solved by HiGHS at every step (a host loop).

The paper's own online scheme, the reference the closed form is checked against, and the
"LP per step" rows of Table II. It reads the controller's chain through the protocol (sets
outer to inner, one law per set) and follows the paper step by step: find the innermost set
with ``x - r`` inside; the innermost one means the high-gain law (no LP); otherwise solve the LP
of that set and the next (always feasible); outside all shifted sets solve the outermost LP
(24)-(27), falling back to the low-gain law when it is infeasible. The feedforward is the
explicit window sum (12), independent of the backward recursion used online.
"""

from __future__ import annotations

import time

import jax
import numpy as np
from scipy.optimize import linprog

from ._controllers import HostController, JaxController
from ._plant import check_plant, identity
from ._trajectory import Status, Trajectory

__all__ = ["LPController", "solve_pair_lp"]

_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def solve_pair_lp(outer, inner, x, outer_offset, inner_offset):
    """LP (24)-(27) generalised to offsets, by HiGHS, in the variables ``(z, c)``:

        min c  s.t.  F_P (z - c p) <= c g_P,  F_O (x - z - (1-c) o) <= (1-c) g_O,  0 <= c <= 1.

    Returns ``(c, z)``, or None if the LP is infeasible. (IC: ``P = Omega_v, p = 0,
    O = Omega_o, o = r``.)
    """
    F_out, g_out = np.asarray(outer.F), np.asarray(outer.g)
    F_in, g_in = np.asarray(inner.F), np.asarray(inner.g)
    n = x.size
    p, o = outer_offset, inner_offset
    A1 = np.hstack([F_out, -(g_out + F_out @ p)[:, None]])
    A2 = np.hstack([-F_in, (g_in + F_in @ o)[:, None]])
    b2 = g_in + F_in @ o - F_in @ x
    res = linprog(
        np.r_[np.zeros(n), 1.0],
        A_ub=np.vstack([A1, A2]),
        b_ub=np.r_[np.zeros(len(g_out)), b2],
        bounds=[(None, None)] * n + [(0.0, 1.0)],
        method="highs",
        options=_OPTIONS,
    )
    if res.status == 2:
        return None
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed on the interpolation LP: {res.message}")
    return res.x[-1], res.x[:n]


def _window_feedforward(law, r):
    """Eq. (12): ``l_k = sum_{i=1}^{min(N, M-k)} S^{-1} B' (Ac')^{i-1} Q r_{k+i}``."""
    Ac, SB, Q = np.asarray(law.Ac), np.asarray(law.ff), np.asarray(law.Q)
    M, N = len(r) - 1, law.horizon
    out = np.zeros((M, SB.shape[0]))
    power = np.eye(Ac.shape[0])
    for i in range(1, min(N, M) + 1):
        out[: M - i + 1] += r[i : M + 1] @ (SB @ power @ Q).T
        power = power @ Ac.T
    return out


def _inside(S, y) -> bool:
    return bool(np.all(np.asarray(S.F) @ y <= np.asarray(S.g) + 1e-12))


class LPController(HostController):
    """An IC or eIC controller (not safe) whose LPs are solved by HiGHS every step.

    The paper's online scheme: LP (24)-(27) (eIC: (32)-(35), (38)-(41)) as a generic LP per
    step, then the convex combination of the tracking laws (8); the reference of the tests and
    the LP rows of Table II.

    ``simulate`` returns a `Trajectory` of NumPy arrays; ``solve_time[k]`` is the time of
    step ``k``'s law (LPs included). With ``plant=`` (``icjax._plant``) the loop is, per step,
    ``y = output(x)``, the law at ``y``, ``x = plant(x, u, w_k)`` (the JAX functions called once
    per step, on one run), ``Trajectory.x`` the outputs and ``plant_x`` the plant's states.
    """

    def __init__(self, controller: JaxController):
        if not isinstance(controller, JaxController) or not controller.pairs:
            raise TypeError(f"LPController: expected an IC or eIC controller, got {type(controller).__name__}")
        if controller.safe:
            raise ValueError("LPController: the safe variants are simulated by icjax.simulate only")
        self.controller = jax.device_get(controller)

    @property
    def problem(self):
        """The controller: its ``Q, R, X, U`` define the summaries."""
        return self.controller

    def _law(self, x, r, ff, k):
        """``(u, c per pair, infeasible)`` of the chain law with LPs, at step ``k``."""
        ctrl = self.controller
        sets, laws, L = ctrl.sets, ctrl.laws, len(ctrl.pairs)
        c = np.zeros(L)
        level = max((j for j in range(1, L + 1) if _inside(sets[j], x - r)), default=0)
        if level == L:  # the innermost (high-gain) region: no LP
            return np.asarray(laws[L].K) @ x + ff[L][k], c, False
        sol = solve_pair_lp(sets[level], sets[level + 1], x, r if level else np.zeros_like(x), r)
        ci, z = sol if sol is not None else (1.0, x)  # the outermost LP only can be infeasible
        c[level] = ci
        outer, inner = laws[level], laws[level + 1]
        u = np.asarray(outer.K) @ z + ci * ff[level][k] + np.asarray(inner.K) @ (x - z) + (1 - ci) * ff[level + 1][k]
        return u, c, sol is None

    def simulate(self, x0, reference, w=None, plant=None, output=None) -> Trajectory:
        ctrl = self.controller
        r = np.asarray(reference, dtype=float)
        n, m = np.shape(ctrl.B)
        x = np.asarray(x0, dtype=float)
        check_plant(plant, output, x.shape, x.dtype, n, m, None if w is None else np.shape(w)[1:])
        w = np.zeros((len(r) - 1, n)) if w is None else np.asarray(w, dtype=float)
        A, B = np.asarray(ctrl.A), np.asarray(ctrl.B)
        observe = identity if output is None else output
        ff = [_window_feedforward(law, r) for law in ctrl.laws]
        M = len(r) - 1
        xs, ys, us, cs, status, times = [x], [], [], [], np.zeros(M, np.int8), np.zeros(M)
        for k in range(M):
            y = np.asarray(observe(x), dtype=float)
            t0 = time.perf_counter()
            finite = np.all(np.isfinite(y)) and np.all(np.isfinite(np.asarray(x, dtype=float)))
            if finite:
                u_raw, c, infeasible = self._law(y, r[k], ff, k)
            else:  # no LP at a NaN or inf state: the run has failed, flagged from this step on
                u_raw, c, infeasible = np.full(m, np.nan), np.zeros(len(ctrl.pairs)), False
            u = np.clip(u_raw, ctrl.box.lower, ctrl.box.upper)
            times[k] = time.perf_counter() - t0
            status[k] = (Status.SATURATED if np.any(np.abs(u - u_raw) > 1e-12) else 0) | (Status.INFEASIBLE if infeasible else 0)
            status[k] |= 0 if finite and np.all(np.isfinite(u)) else Status.NON_FINITE
            x = A @ x + B @ u + w[k] if plant is None else np.asarray(plant(x, u, w[k]), dtype=float)
            xs.append(x)
            ys.append(y)
            us.append(u)
            cs.append(c[0] if len(c) == 1 else c)
        if plant is None:
            return Trajectory(x=np.array(xs), u=np.array(us), c=np.array(cs), status=status, solve_time=times)
        ys.append(np.asarray(observe(x), dtype=float))
        return Trajectory(x=np.array(ys), u=np.array(us), c=np.array(cs), status=status, solve_time=times, plant_x=np.array(xs))

    def simulate_batch(self, x0s, references, w=None, plant=None, output=None) -> Trajectory:
        ws = [None] * len(x0s) if w is None else w
        runs = [self.simulate(x0, r, wk, plant=plant, output=output) for x0, r, wk in zip(x0s, references, ws)]
        return jax.tree_util.tree_map(lambda *a: np.stack(a), *runs)
