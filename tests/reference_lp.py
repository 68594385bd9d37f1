"""Independent reference: the paper's LPs solved by SciPy's HiGHS, and a NumPy closed loop."""

import numpy as np
from scipy.optimize import linprog


def pair_lp(F_out, g_out, F_in, g_in, x, outer_offset, inner_offset):
    """min c s.t. F_out (z - c p) <= c g_out, F_in (x - z - (1-c) o) <= (1-c) g_in, 0 <= c <= 1.

    With p = 0, o = r this is LP (24)-(27). Returns (c, z) or None if infeasible.
    """
    n = x.size
    p, o = outer_offset, inner_offset
    # variables (z, c)
    A1 = np.hstack([F_out, -(g_out + F_out @ p)[:, None]])
    b1 = np.zeros(len(g_out))
    A2 = np.hstack([-F_in, (g_in + F_in @ o)[:, None]])
    b2 = g_in + F_in @ o - F_in @ x
    res = linprog(
        np.r_[np.zeros(n), 1.0],
        A_ub=np.vstack([A1, A2]),
        b_ub=np.r_[b1, b2],
        bounds=[(None, None)] * n + [(0.0, 1.0)],
        method="highs",
        options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    )
    if res.status == 2:
        return None
    assert res.status == 0, res.message
    return res.x[-1], res.x[:n]


def numpy_closed_loop(ctrl, kind, x0, r):
    """IC / eIC closed loop with HiGHS per step and the DESIGN conventions (saturation,
    low-gain fallback, shortcut in Omega_o). Feedforward by explicit window sums."""
    A, B = np.asarray(ctrl.A), np.asarray(ctrl.B)
    lower, upper = np.asarray(ctrl.box.lower), np.asarray(ctrl.box.upper)
    M = len(r) - 1

    def ff(law):
        Ac, S_B, Q = np.asarray(law.Ac), np.asarray(law.ff), np.asarray(law.Q)
        N = law.horizon
        out = np.zeros((M, B.shape[1]))
        for k in range(M):
            for i in range(1, min(N, M - k) + 1):
                out[k] += S_B @ np.linalg.matrix_power(Ac.T, i - 1) @ Q @ r[k + i]
        return out

    def K(law):
        return np.asarray(law.K)

    def sets(S):
        return np.asarray(S.F), np.asarray(S.g)

    x = np.asarray(x0, dtype=float)
    xs, us = [x], []
    if kind == "ic":
        lo, lv = ff(ctrl.high), ff(ctrl.low)
        Fv, gv = sets(ctrl.omega_low)
        Fo, go = sets(ctrl.omega_high)
    else:
        lo, ls, lv = ff(ctrl.high), ff(ctrl.mid), ff(ctrl.low)
        Fv, gv = sets(ctrl.omega_low)
        Fs, gs = sets(ctrl.omega_mid)
        Fo, go = sets(ctrl.omega_high)
    zero = np.zeros_like(x)
    for k in range(M):
        rk = r[k]
        if kind == "ic":
            if np.all(Fo @ (x - rk) <= go + 1e-12):
                u = K(ctrl.high) @ x + lo[k]
            else:
                sol = pair_lp(Fv, gv, Fo, go, x, zero, rk)
                c, zv = sol if sol is not None else (1.0, x)
                u = K(ctrl.low) @ zv + c * lv[k] + K(ctrl.high) @ (x - zv) + (1 - c) * lo[k]
        else:
            if np.all(Fo @ (x - rk) <= go + 1e-12):
                u = K(ctrl.high) @ x + lo[k]
            elif np.all(Fs @ (x - rk) <= gs + 1e-12):
                sol = pair_lp(Fs, gs, Fo, go, x, rk, rk)
                c2, zs = sol
                u = K(ctrl.mid) @ zs + c2 * ls[k] + K(ctrl.high) @ (x - zs) + (1 - c2) * lo[k]
            else:
                sol = pair_lp(Fv, gv, Fs, gs, x, zero, rk)
                c1, zv = sol if sol is not None else (1.0, x)
                u = K(ctrl.low) @ zv + c1 * lv[k] + K(ctrl.mid) @ (x - zv) + (1 - c1) * ls[k]
        u = np.clip(u, lower, upper)
        x = A @ x + B @ u
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)
