"""Warm starts of the MPC's QPs: the previous step's solution shifted by one stage.

Nominally (``w = 0``, the model exact) the shifted plan ``(u_{1|k-1}, ..., u_{N-1|k-1}, ...)``
is the next step's optimum on the same active set, which is what an active-set solver (DAQP)
gains from; under disturbances the measured state moves the optimum and an interior-point or
proximal solver (ProxSuite) can do better cold. The modes: ``"shift"`` (primal and
multipliers), ``"shift_primal"``, ``"none"``; ``"auto"`` picks by solver (`auto_mode`).
"""

from __future__ import annotations

import numpy as np

from .backends import WarmStart
from .qp import shift

__all__ = ["auto_mode", "shifted", "Plans"]


def auto_mode(solver: str) -> str:
    """``warm_start="auto"``: the shifted solution for DAQP (its active set), a cold start for
    ProxSuite (measured under disturbances on the paper example: 1.2 ms cold against 5.2 ms
    shifted per step; nominally the shift is exact and faster, 0.5 ms), none for the others."""
    return {"daqp": "shift", "proxsuite": "none"}.get(solver, "none")


class Plans:
    """Per loop of a batch, the last good solution (kept through failed steps, shifted) and
    whether it has its multipliers: what the next step's warm start and fallback come from."""

    def __init__(self, B: int):
        self.prev, self.prev_qp = None, None
        self.has_plan = np.zeros(B, dtype=bool)
        self.has_dual = np.zeros(B, dtype=bool)

    def record(self, qp, order, results, plans) -> None:
        """Keep step ``k``'s solutions (in ``order``): a failed loop keeps its shifted plan."""
        B = len(self.has_plan)
        new = {
            "primal": np.zeros((B, qp.nv)),
            "y": np.zeros((B, qp.A.shape[0])),
            "z": np.zeros((B, qp.C.shape[0])),
            "zb": np.zeros((B, qp.nv)),
        }
        for b, sol in zip(order, results):
            if sol.ok:
                new["primal"][b] = sol.primal
                for key in ("y", "z", "zb"):
                    if getattr(sol, key) is not None:
                        new[key][b] = getattr(sol, key)
            elif plans[b] is not None:
                new["primal"][b] = plans[b]
            self.has_dual[b] = sol.ok and sol.z is not None
            self.has_plan[b] = sol.ok or plans[b] is not None
        self.prev, self.prev_qp = new, qp


def shifted(mode: str, qp, plans: Plans):
    """Per loop, the previous plan shifted onto ``qp``'s stages (None without one: the fallback
    of a failed step) and the `WarmStart` that ``mode`` asks for."""
    B, prev = len(plans.has_plan), plans.prev
    if prev is None:
        return [None] * B, [WarmStart()] * B
    lay, N0, N = qp.layout, plans.prev_qp.N, qp.N
    P = shift(prev["primal"], lay.primal, N0, N)
    kept = [P[b] if plans.has_plan[b] else None for b in range(B)]
    if mode == "none":
        return kept, [WarmStart()] * B
    if mode == "shift":
        Y, Z, ZB = (shift(prev[key], groups, N0, N) for key, groups in (("y", lay.eq), ("z", lay.ineq), ("zb", lay.primal)))
    guesses = []
    for b in range(B):
        if kept[b] is None:
            guesses.append(WarmStart())
        elif mode == "shift" and plans.has_dual[b]:
            guesses.append(WarmStart(P[b], Y[b], Z[b], ZB[b]))
        else:
            guesses.append(WarmStart(P[b]))
    return kept, guesses
