"""The options of `icjax.MPC` as one immutable value, validated in one place.

`MPC` takes them as keywords (its docstring says what each does); `MPCSettings` holds them,
checks each once when it is made (a ``ValueError`` naming the option), and is what the MPC of a
block-diagonal problem (`icjax.decoupled` of MPCs) is rebuilt from.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

from .backends import BACKENDS

__all__ = ["MPCSettings", "SOLVERS", "FORMULATIONS", "WARM_STARTS", "DENSE_BACKENDS"]

#: the accepted ``solver=`` names
SOLVERS = ("auto",) + BACKENDS
FORMULATIONS = ("auto", "condensed", "sparse")
WARM_STARTS = ("auto", "shift", "shift_primal", "none")
DENSE_BACKENDS = ("PrimalDualLDLT", "PrimalLDLT", "Automatic")


def _one_of(name: str, value, allowed: tuple) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def _positive_int(name: str, value, what: str = "a positive integer") -> None:
    try:
        ok = not isinstance(value, bool) and int(value) == value and value >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be {what}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class MPCSettings:
    """Every option of `icjax.MPC` (see its docstring), checked on construction."""

    solver: str = "auto"
    horizon: Optional[int] = None
    shrinking: bool = True
    formulation: str = "auto"
    tol: float = 1e-9
    warm_start: str = "auto"
    max_iter: int = 100
    on_failure: str = "fallback"
    solver_options: Optional[dict] = None
    u_tol: float = 1e-7
    dense_backend: str = "PrimalDualLDLT"
    tighten: bool = False

    def __post_init__(self):
        _one_of("solver", self.solver, SOLVERS)
        _one_of("formulation", self.formulation, FORMULATIONS)
        _one_of("warm_start", self.warm_start, WARM_STARTS)
        _one_of("on_failure", self.on_failure, ("fallback", "raise"))
        _one_of("dense_backend", self.dense_backend, DENSE_BACKENDS)
        if self.horizon is not None:
            _positive_int("horizon", self.horizon)
        try:
            tol_ok = 0 < self.tol < 1
        except TypeError:
            tol_ok = False
        if not tol_ok:
            raise ValueError(f"tol must be in (0, 1) (a relative tolerance), got {self.tol!r}")
        _positive_int("max_iter", self.max_iter)
        try:
            u_tol_ok = math.isfinite(float(self.u_tol))  # < 0 flags every input (a test's device)
        except (TypeError, ValueError):
            u_tol_ok = False
        if not u_tol_ok:
            raise ValueError(f"u_tol must be a finite number, got {self.u_tol!r}")
        if self.solver_options is not None and not isinstance(self.solver_options, dict):
            raise ValueError(f"solver_options must be a dict of the backend's settings or None, got {self.solver_options!r}")

    def replace(self, **changes) -> "MPCSettings":
        """A copy with ``changes`` (checked again)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The options as `icjax.MPC`'s keywords."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
