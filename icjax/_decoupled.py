"""One controller per axis: `decoupled` runs several JAX controllers side by side as one.

Part ``i`` acts on its own block of the state, the reference and the input, in the order the
parts are given: with ``n_i, m_i`` the parts' sizes, the combined controller has state
``x = (x_1, ..., x_P)`` (``n = sum n_i``), reference ``r = (r_1, ..., r_P)`` and input ``u =
(u_1, ..., u_P)`` (``m = sum m_i``), and its step is

    u_i, status_i = step_i(x_i, r_i)   for every part i,     status = status_1 | ... | status_P,

each part with its own sets, laws, feedforward, saturation, safety filter and memory. The
combined controller is a `JaxController` (a pytree holding the parts only): everything the
protocol needs is derived from the parts, block by block,

    A = diag(A_1, ..., A_P),  B = diag(B_i),  Q = diag(Q_i),  R = diag(R_i),
    X = X_1 x ... x X_P,  U = U_1 x ... x U_P,  Omega_v = Omega_v,1 x ... x Omega_v,P,

so the default plant is the parts' models side by side, and the cost (1) and the
violations are the sums and maxima of the parts' (a reference is flagged outside the domain
when any part's block is outside its own). If every part is safe, the product of their
``Omega_v`` is invariant and no part leaves ``X_i`` or ``U_i`` (the proof per part).

Parts may be IC, eIC or saturated LQR, safe or not, of different sizes and different
horizons ``N_i``: each part's feedforward uses its own window, and the combined ``horizon``
(the preview `export_c` asks for) is ``max N_i``, of which a part reads the first ``N_i + 1``
rows. The coefficients are concatenated: ``c`` has ``sum_i size(c_i)`` entries (IC and the
LQR one each, eIC two), `DecoupledController.split_c` returns them per part.
"""

from __future__ import annotations

import dataclasses
from functools import reduce

import jax
import jax.numpy as jnp
import numpy as np

from ._controllers import HostController, InputBox, JaxController, StepInfo
from ._polytope import Polytope

__all__ = ["DecoupledController", "decoupled"]


def _xp(arrays):
    """JAX while any block is traced (``vmap`` over a stack, ``grad`` through `redesign`), else
    NumPy: concrete blocks give concrete products, which stay constants inside a ``jit`` (the
    summaries then skip the zero weights off the diagonal blocks, as for a designed
    controller's own ``Q``)."""
    return jnp if any(isinstance(a, jax.core.Tracer) for a in arrays) else np


def _block_diag(blocks):
    """``diag(b_1, ..., b_P)`` of ``(..., p_i, q_i)`` blocks (leading axes of a stack broadcast)."""
    xp = _xp(blocks)
    blocks = [xp.asarray(b) for b in blocks]
    lead = np.broadcast_shapes(*(np.shape(b)[:-2] for b in blocks))
    dtype = xp.result_type(*blocks)
    cols = [np.shape(b)[-1] for b in blocks]
    rows = []
    for i, b in enumerate(blocks):
        p = np.shape(b)[-2]
        row = [
            xp.broadcast_to(xp.asarray(b, dtype), lead + (p, q)) if j == i else xp.zeros(lead + (p, q), dtype)
            for j, q in enumerate(cols)
        ]
        rows.append(xp.concatenate(row, axis=-1))
    return xp.concatenate(rows, axis=-2)


def _concat(vectors):
    xp = _xp(vectors)
    return xp.concatenate([xp.asarray(v) for v in vectors], axis=-1)


def _product(polytopes) -> Polytope:
    """``P_1 x ... x P_k``: block-diagonal rows, stacked offsets."""
    return Polytope(_block_diag([P.F for P in polytopes]), _concat([P.g for P in polytopes]))


def _slices(sizes):
    edges = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    return tuple(slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DecoupledController(JaxController):
    """Controllers on separate blocks of the state, as one `JaxController` (`decoupled`).

    Attributes
    ----------
    parts : tuple of JaxController
        In block order; each a designed controller (IC, eIC, saturated LQR).

    The protocol's ``A, B, X, U, box, cost, domain, laws`` are derived from the parts (see
    the module docstring); ``horizon`` is the longest part's; ``safe`` (``robust``) means
    every part is.
    """

    parts: tuple

    # ------------------------------------------------------------------ blocks
    @property
    def state_slices(self) -> tuple:
        """Part ``i``'s block of the state and the reference: ``x[state_slices[i]]``."""
        return _slices([np.shape(p.A)[-1] for p in self.parts])

    @property
    def input_slices(self) -> tuple:
        """Part ``i``'s block of the input: ``u[input_slices[i]]``."""
        return _slices([np.shape(p.B)[-1] for p in self.parts])

    def _c_sizes(self):
        return [len(p.pairs) if len(p.pairs) > 1 else 1 for p in self.parts]  # eIC: (c1, c2); IC, LQR: c

    def split_c(self, c) -> tuple:
        """``c`` (``(..., sum_i size(c_i))``, a step's or a `Trajectory`'s) per part, each in
        its part's own shape: ``(...)`` for IC and the LQR, ``(..., 2)`` for eIC."""
        c = jnp.asarray(c)
        sizes = self._c_sizes()
        return tuple(c[..., s] if size > 1 else c[..., s.start] for s, size in zip(_slices(sizes), sizes))

    # ------------------------------------------------------------------ the protocol
    @property
    def A(self):
        return _block_diag([p.A for p in self.parts])

    @property
    def B(self):
        return _block_diag([p.B for p in self.parts])

    @property
    def X(self) -> Polytope:
        return _product([p.X for p in self.parts])

    @property
    def U(self) -> Polytope:
        return _product([p.U for p in self.parts])

    @property
    def box(self) -> InputBox:
        return InputBox(_concat([p.box.lower for p in self.parts]), _concat([p.box.upper for p in self.parts]))

    @property
    def cost(self) -> tuple:
        return _block_diag([p.Q for p in self.parts]), _block_diag([p.R for p in self.parts])

    @property
    def domain(self) -> Polytope:
        """``Omega_v,1 x ... x Omega_v,P``."""
        return _product([p.domain for p in self.parts])

    @property
    def omega_low(self) -> Polytope:
        return _product([p.omega_low for p in self.parts])

    @property
    def laws(self) -> tuple:
        """Every part's laws, part after part (what `feedforwards` returns one sequence for)."""
        return sum((tuple(p.laws) for p in self.parts), ())

    @property
    def pairs(self) -> tuple:
        return ()  # the combined controller does not interpolate (its parts do)

    @property
    def horizon(self) -> int:
        """The longest preview ``max N_i``."""
        return max(p.horizon for p in self.parts)

    @property
    def safe(self) -> bool:
        return all(p.safe for p in self.parts)

    @property
    def robust(self) -> bool:
        return all(p.robust for p in self.parts)

    def feedforwards(self, reference) -> tuple:
        """Each part's feedforwards of its block of ``reference (M+1, ..., n)``, part after part."""
        return sum((p.feedforwards(reference[..., s]) for p, s in zip(self.parts, self.state_slices)), ())

    def initial_memory(self) -> tuple:
        return tuple(p.initial_memory() for p in self.parts)

    def control(self, x, r, ff, memory):
        """Every part's step on its blocks; ``u`` concatenated, the status bits OR-ed, ``c``
        concatenated (`split_c`), the pivots summed, the deciding pairs per part."""
        us, infos, memories, start = [], [], [], 0
        for part, s, mem in zip(self.parts, self.state_slices, memory):
            count = len(part.laws)
            u, info, mem = part.control(x[s], r[s], tuple(ff[start : start + count]), mem)
            start += count
            us.append(u)
            infos.append(info)
            memories.append(mem)
        info = StepInfo(
            c=jnp.concatenate([jnp.reshape(i.c, (-1,)) for i in infos]),
            status=reduce(jnp.bitwise_or, [i.status for i in infos]),
            pivots=sum(i.pivots for i in infos).astype(jnp.int16),
            pair=jnp.stack([i.pair for i in infos]),  # per part
        )
        return jnp.concatenate(us), info, tuple(memories)


def decoupled(controllers) -> DecoupledController:
    """One controller per axis: run ``controllers`` side by side as one JAX controller.

    Part ``i`` acts on its own block of the state, reference and input, in the order given
    (module docstring), with its own law (IC: LP (24)-(27) and the tracking laws (8); eIC:
    (32)-(35), (38)-(41); the LQR: (8)); the cost (1) is the sum of the parts'. It works wherever a JAX controller does (`icjax.init`/`icjax.step`,
    `icjax.simulate`, `icjax.simulate_batch`, `icjax.monte_carlo`, `icjax.redesign` with
    ``parts=``, `icjax.stack`, `icjax.export_c`).

    Parameters
    ----------
    controllers : sequence of JaxController, or of MPC
        IC, eIC or saturated LQR designs, safe or not, of any sizes and horizons (one design
        each, not stacks). A `DecoupledController` among them contributes its parts. Or only
        `icjax.MPC` controllers with the same options and horizon: then the result is one `MPC`
        on ``TrackingProblem.decoupled`` of their problems (its QP is theirs side by side).

    Returns
    -------
    DecoupledController (or MPC)
        Per step: ``u = (u_1, ..., u_P)``, status the OR of the parts' bits, ``c`` the parts'
        coefficients concatenated (``sum_i size(c_i)``: IC and LQR 1, eIC 2; see `split_c`).

    Raises
    ------
    ValueError
        No controllers, or a stack of designs among them.
    TypeError
        ``controllers`` not a sequence (None, a dict, a string), or something in it that is
        not a JAX controller (a host controller other than `icjax.MPC`, or MPCs mixed with
        JAX controllers).

    Examples
    --------
    The Crazyflie's two axes, IC on the lateral one and the saturated LQR on the vertical one:

    >>> from icjax import quadrotor
    >>> lateral, vertical = quadrotor.axis_problems(N=50)
    >>> Q, R = quadrotor.AXIS_WEIGHTS
    >>> dec = icjax.decoupled([icjax.design_ic(lateral, low=(Q, 10 * R)), icjax.design_lqr(vertical, low=(Q, 10 * R))])
    >>> dec.A.shape, dec.B.shape, dec.state_slices
    ((4, 4), (4, 2), (slice(0, 2, None), slice(2, 4, None)))
    >>> tr = icjax.simulate(dec, np.zeros(4), icjax.references.crazyflie_step(M=300))
    >>> tr.x.shape, [c.shape for c in dec.split_c(tr.c)]
    ((301, 4), [(300,), (300,)])
    """
    if isinstance(controllers, (JaxController, HostController)):
        raise ValueError("controllers must be a sequence of controllers, got a single controller")
    if isinstance(controllers, (str, bytes, dict)) or not hasattr(controllers, "__iter__"):
        raise TypeError(f"decoupled: controllers must be a sequence of controllers (a list), got {type(controllers).__name__}")
    controllers = list(controllers)
    if not controllers:
        raise ValueError("decoupled: controllers must hold at least one controller, got none")
    from .mpc import MPC, decoupled_mpc

    if all(isinstance(c, MPC) for c in controllers):  # one MPC on the block-diagonal problem
        return decoupled_mpc(controllers)
    parts = []
    for i, c in enumerate(controllers):
        if isinstance(c, HostController) or not isinstance(c, JaxController):
            raise TypeError(
                f"decoupled: controllers[{i}] is a {type(c).__name__}; decoupled takes JAX controllers (IC, eIC, saturated LQR)"
            )
        if np.ndim(c.A) != 2:
            raise ValueError(
                f"decoupled: controllers[{i}] is a stack of designs (A of shape {np.shape(c.A)}); pass single "
                "designs and stack the decoupled controllers with icjax.stack"
            )
        parts.extend(c.parts if isinstance(c, DecoupledController) else [c])
    return DecoupledController(parts=tuple(parts))
