"""The Crazyflie's per-axis controllers (``icjax.quadrotor.axis_problems`` with a short
preview), designed once per test process and shared by the test modules that need them."""

import functools

import icjax
from icjax import quadrotor as q


@functools.lru_cache(maxsize=None)
def axis_controllers(N: int = 50) -> dict:
    """IC on the lateral axis; IC (safe) and the saturated LQR (safe) on the vertical one.
    Low-gain weights ``(Q, 10 R)`` of `icjax.quadrotor.AXIS_WEIGHTS`."""
    lateral, vertical = q.axis_problems(N=N)
    Q, R = q.AXIS_WEIGHTS
    return {
        "lateral-ic": icjax.design_ic(lateral, low=(Q, 10 * R)),
        "vertical-ic-safe": icjax.design_ic(vertical, low=(Q, 10 * R), safe=True),
        "vertical-lqr-safe": icjax.design_lqr(vertical, low=(Q, 10 * R), safe=True),
    }
