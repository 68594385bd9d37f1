"""Figures: 2-D polytopes, the state plane with trajectories, tracking, coefficients, inputs.

Matplotlib is imported lazily so that ``import icjax`` stays light. Every function draws on
an ``Axes`` it is given (or a new one) and returns it; saving is the caller's choice.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "polytope_outline",
    "plot_polytope",
    "plot_sets",
    "plot_state_plane",
    "plot_tracking",
    "plot_signals",
    "plot_histograms",
]


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots()
    return ax


def polytope_outline(P) -> np.ndarray:
    """Vertices of a 2-D polytope in counter-clockwise order, closed (first repeated)."""
    V = P.vertices()
    if V.shape[1] != 2:
        raise ValueError(f"polytope_outline: only 2-D polytopes can be drawn, got n = {V.shape[1]}")
    centre = V.mean(axis=0)
    order = np.argsort(np.arctan2(V[:, 1] - centre[1], V[:, 0] - centre[0]))
    V = V[order]
    return np.vstack([V, V[:1]])


def plot_polytope(P, ax=None, shift=None, **style):
    """Fill and outline ``P`` (optionally ``P + shift``)."""
    ax = _axes(ax)
    V = polytope_outline(P) + (0.0 if shift is None else np.asarray(shift))
    fill = dict(alpha=style.pop("alpha", 0.15), color=style.get("color"))
    ax.fill(V[:, 0], V[:, 1], **fill)
    ax.plot(V[:, 0], V[:, 1], **style)
    return ax


SET_STYLE = {
    "omega_low": dict(color="tab:blue", label=r"$\Omega^v$ (low gain)"),
    "omega_mid": dict(color="tab:green", label=r"$\Omega^s$ (eIC middle)"),
    "omega_high": dict(color="tab:red", label=r"$\Omega^o$ (high gain)"),
}


# Trajectory colours distinct from the set colours above.
TRAJECTORY_COLORS = ["black", "tab:orange", "tab:purple", "tab:brown", "tab:olive", "tab:cyan", "tab:pink"]


def plot_sets(controller, ax=None, X=None):
    """The invariant sets of a 2-D controller (and the state constraints ``X``)."""
    ax = _axes(ax)
    if X is not None:
        plot_polytope(X, ax, color="0.5", linestyle="--", alpha=0.0, label=r"$\mathcal{X}$")
    for name, style in SET_STYLE.items():
        S = getattr(controller, name, None)
        if S is not None:
            plot_polytope(S, ax, **style)
    ax.set_xlabel(r"$x_1$")
    ax.set_ylabel(r"$x_2$")
    ax.legend(loc="best", fontsize="small")
    return ax


def plot_state_plane(controller, trajectories: dict, ax=None, X=None, reference=None):
    """Sets plus state trajectories ``{label: x (M+1, 2)}``."""
    ax = plot_sets(controller, ax, X)
    if reference is not None:
        ax.plot(reference[:, 0], reference[:, 1], "k:", lw=1, label="reference")
    for (label, x), color in zip(trajectories.items(), TRAJECTORY_COLORS * 4):
        x = np.asarray(x)
        ax.plot(x[:, 0], x[:, 1], lw=1.2, color=color, label=label)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small")
    return ax


def plot_tracking(reference, trajectories: dict, ax=None, state: int = 0, title=None):
    """State ``state`` of each trajectory against the reference (the paper's Figs. 3-5)."""
    ax = _axes(ax)
    k = np.arange(len(reference))
    ax.plot(k, reference[:, state], "k--", lw=1.5, label="reference")
    for label, x in trajectories.items():
        ax.plot(k, np.asarray(x)[:, state], lw=1.2, label=label)
    ax.set_xlabel("k")
    ax.set_ylabel(rf"$x_{state + 1}$")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize="small")
    return ax


def plot_signals(signals: dict, ax=None, ylabel="", step=True):
    """Per-step signals ``{label: (M,) or (M, k)}`` such as ``c_k`` or ``u_k``."""
    ax = _axes(ax)
    for label, s in signals.items():
        s = np.asarray(s)
        s = s[:, None] if s.ndim == 1 else s
        for j in range(s.shape[1]):
            name = label if s.shape[1] == 1 else f"{label} [{j + 1}]"
            if step:
                ax.step(np.arange(len(s)), s[:, j], where="post", lw=1.0, label=name)
            else:
                ax.plot(s[:, j], lw=1.0, label=name)
    ax.set_xlabel("k")
    ax.set_ylabel(ylabel)
    ax.legend(loc="best", fontsize="small")
    return ax


def plot_histograms(samples: dict, ax=None, bins=60, density=True, xlabel="J (eq. (1))", title=None, fontsize="small"):
    """Step histograms of several samples ``{label: (runs,)}`` on the same ``bins`` (e.g. the
    per-run costs of a `monte_carlo` study per controller)."""
    ax = _axes(ax)
    for label, v in samples.items():
        ax.hist(np.asarray(v), bins=bins, histtype="step", density=density, lw=1.2, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density" if density else "runs")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=fontsize)
    return ax
