"""IC and eIC with the interpolation LP solved by HiGHS at every step (a host loop).

The reference implementation the closed form is checked against, and the "LP per step"
rows of Table II. Same conventions as ``simulate``: shortcut when ``x - r in Omega_o``,
saturation onto ``U``, low-gain fallback when the LP is infeasible. The feedforward is the
explicit window sum (12), independent of the backward recursion used online.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import linprog

from ._controllers import EICController, ICController
from ._trajectory import Trajectory

__all__ = ["solve_pair_lp", "simulate_lp"]

_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def solve_pair_lp(outer, inner, x, outer_offset, inner_offset):
    """LP (24)-(27) generalised to offsets, by HiGHS, in the variables ``(z, c)``:

        min c  s.t.  F_P (z - c p) <= c g_P,  F_O (x - z - (1-c) o) <= (1-c) g_O,  0 <= c <= 1.

    Returns ``(c, z)`` or None if infeasible. (IC: ``P = Omega_v, p = 0, O = Omega_o, o = r``.)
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
        Li = SB @ power @ Q
        out[: M - i + 1] += r[i : M + 1] @ Li.T
        power = power @ Ac.T
    return out


def _inside(S, y):
    return bool(np.all(np.asarray(S.F) @ y <= np.asarray(S.g) + 1e-12))


def _blend(outer, l_outer, inner, l_inner, x, z, c):
    return np.asarray(outer.K) @ z + c * l_outer + np.asarray(inner.K) @ (x - z) + (1 - c) * l_inner


def _ic_step(ctrl, x, r, k, ff):
    lo, lv = ff
    if _inside(ctrl.omega_high, x - r):
        return np.asarray(ctrl.high.K) @ x + lo[k], 0.0, False
    sol = solve_pair_lp(ctrl.omega_low, ctrl.omega_high, x, np.zeros_like(x), r)
    c, zv = sol if sol is not None else (1.0, x)
    return _blend(ctrl.low, lv[k], ctrl.high, lo[k], x, zv, c), c, sol is None


def _eic_step(ctrl, x, r, k, ff):
    lo, ls, lv = ff
    if _inside(ctrl.omega_high, x - r):
        return np.asarray(ctrl.high.K) @ x + lo[k], (0.0, 0.0), False
    if _inside(ctrl.omega_mid, x - r):
        c2, zs = solve_pair_lp(ctrl.omega_mid, ctrl.omega_high, x, r, r)
        return _blend(ctrl.mid, ls[k], ctrl.high, lo[k], x, zs, c2), (0.0, c2), False
    sol = solve_pair_lp(ctrl.omega_low, ctrl.omega_mid, x, np.zeros_like(x), r)
    c1, zv = sol if sol is not None else (1.0, x)
    return _blend(ctrl.low, lv[k], ctrl.mid, ls[k], x, zv, c1), (c1, 0.0), sol is None


def simulate_lp(controller, x0, reference) -> Trajectory:
    """Closed loop of IC/eIC with HiGHS per step; ``solve_time`` is the time of each step's law."""
    if isinstance(controller, ICController):
        step, laws = _ic_step, (controller.high, controller.low)
    elif isinstance(controller, EICController):
        step, laws = _eic_step, (controller.high, controller.mid, controller.low)
    else:
        raise TypeError(f"simulate_lp: expected an IC or eIC controller, got {type(controller).__name__}")
    if controller.safety is not None:
        raise ValueError("simulate_lp: the safe variants are simulated by simulate() only")
    r = np.asarray(reference, dtype=float)
    A, B = np.asarray(controller.A), np.asarray(controller.B)
    lower, upper = np.asarray(controller.box.lower), np.asarray(controller.box.upper)
    ff = tuple(_window_feedforward(law, r) for law in laws)
    M = len(r) - 1
    x = np.asarray(x0, dtype=float)
    xs, us, cs, sat, inf, times = [x], [], [], [], [], []
    for k in range(M):
        t0 = time.perf_counter()
        u_raw, c, infeasible = step(controller, x, r[k], k, ff)
        u = np.clip(u_raw, lower, upper)
        times.append(time.perf_counter() - t0)
        x = A @ x + B @ u
        xs.append(x)
        us.append(u)
        cs.append(c)
        sat.append(bool(np.any(np.abs(u - u_raw) > 1e-12)))
        inf.append(infeasible)
    return Trajectory(
        x=np.array(xs),
        u=np.array(us),
        c=np.array(cs),
        saturated=np.array(sat),
        infeasible=np.array(inf),
        filtered=np.zeros(M, dtype=bool),
        solve_time=np.array(times),
    )
