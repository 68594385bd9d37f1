"""The paper's application end to end: the Crazyflie 2.x's outer loop, on the nonlinear vehicle.

    python experiments/crazyflie.py --out results/crazyflie [--runs 100000] [--mpc 100] [--mpc-long 20] [--quick] [--kinds ic eic lqr]

Two decoupled axes (lateral, vertical) at 100 Hz with an 800-step (8 s) preview, over the 1 kHz
roll PID of ``icjax.quadrotor.cascade_plant`` (RK4, exact acceleration map, roll clip 30 deg),
with the documented gusts (``icjax.quadrotor.gusts``: rms 0.3, tau 0.5 s, clipped at 1 m/s^2).
Design model per axis (``--model``, an ``icjax.quadrotor.DesignModel``): ``rate``, the double
integrator with its acceleration command as a state and the command's rate bounded
(``icjax.quadrotor.rate_integrator``, ``RATE_LIMIT``), the loop closed by
``rate_plant``/``rate_output``; or the plain double integrator (the default, the study committed
first), whose robust designs fail on this vehicle (the module docstring of ``icjax.quadrotor``
says why).
Controllers (``icjax.quadrotor.designs``, weights and boxes documented there): IC,
eIC and the saturated LQR, each nominal, safe (filter onto the nominal Omega_v) and robust safe
(``problem.with_disturbance(W)``), and ``icjax.MPC`` with its defaults at N = 100, 200, 400, 800
(``icjax.quadrotor.mpc``), nominal and constraint-tightened under W.

In order, each file written as soon as its numbers exist:

1. ``designs.json``: the designs (facets, scales, design time); ``sizing.md``/``.json`` and
   ``mismatch.png``: W per axis from the one-step errors of the design model along closed
   loops of the robust laws (with and without their filter) on the vehicle (``icjax.quadrotor.mismatch_box``: margin 1.5, plus the
   gusts' bound), against the committed ``RATE_HALF_WIDTHS``.
2. ``eic.md``/``.json``: where eIC loses (one lateral axis, the linear model, the issue's weights):
   cost per branch of the chain law, and eIC's middle weights swept.
3. ``scenarios.md``/``.json``, ``path_yz.png``, ``signals_step.png``, ``signals_eight.png``: the
   authors' step (no gusts) and a figure-eight (one gust draw) on the vehicle, every controller.
4. ``compute.json``: per-step compute: the JAX closed loops batched (controller and linear model
   only), the generated C step (``icjax.export_c``, ``cc -O2``, host), the MPC's solves.
5. ``preview.json``, ``preview.png``: J and compute against the preview length N.
6. ``monte_carlo.json``, ``hist_J.png``: ``--runs`` random waypoint trajectories
   (``icjax.references.waypoint_family``: 5 waypoints up to 5 cm from the walls, at rest 0.5 s
   before and 1 s after, 3 m/s, 2 m/s^2) with gusts, every JAX controller on the same runs (with
   the runs whose one-step errors left W, and the largest roll); MPC on the first ``--mpc``
   (N = 100) and ``--mpc-long`` (N = 200, 400, 800) of them.
7. ``crazyflie.md``: the tables and the conclusions; ``results.json`` everything.
"""

from __future__ import annotations

import os

if "jax" not in __import__("sys").modules:  # a script's choice: one JAX CPU device per core
    os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # a script, not the library: experiments are float64

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

import icjax  # noqa: E402
from icjax import plotting  # noqa: E402
from icjax import quadrotor as q  # noqa: E402
from icjax.reporting import Results, machine, markdown_table, save_figure  # noqa: E402
from icjax.reporting import c_step_ns as host_c_step_ns  # noqa: E402

KINDS = {"ic": "IC", "eic": "eIC", "lqr": "LQR"}
VARIANTS = {
    "nominal": dict(safe=False, robust=False),
    "safe": dict(safe=True, robust=False),
    "robust safe": dict(safe=True, robust=True),
}
M = 800
DT = 0.01


class Study(NamedTuple):
    """The run's settings, one immutable value built from ``--model`` (`study_of`) and passed to
    whatever needs them."""

    #: every controller's design model (`icjax.quadrotor.vehicle_problems`)
    model: q.DesignModel
    #: how far inside the walls the waypoints lie [m]
    margin: float
    #: the closed loop's plant around the vehicle and its output, the controllers' state (``model.loop``)
    plant: object
    output: object
    #: whether W must also cover the robust laws under their filter (`sizing`)
    fit_filtered: bool
    #: the guarantee study's controllers (`guarantee_study`)
    guarantee: tuple
    #: ``(key, value)`` pairs the run's meta data adds for this model
    meta: tuple
    #: the controller kinds of the run (``--kinds``): designs, scenarios, Monte Carlo, preview sweep;
    #: the eIC study runs where ``"eic"`` is one
    kinds: tuple = tuple(KINDS)


#: the guarantee study's contrast on the rate model: the nominal IC on the same runs with the
#: commands' reference 0 (`quadrotor.rate_reference(command="zero")`), not a trajectory of the model
ZERO_COMMAND = "IC nominal (command reference 0)"

#: Per design model (`--model`). ``margin``: on the rate model a vehicle hovering closer to the
#: walls than the robust Omega_v's reach at rest (1.99 m lateral, 1.22 m vertical) starts outside
#: every robust design's domain, where nothing can be guaranteed against the gusts; the double
#: integrator's study (committed first) put the waypoints anywhere, walls included.
#: ``fit_filtered``: on the rate model W must also cover the loops it is used in, the laws under
#: their filter (the double integrator's study sized it from the laws alone: under the filter
#: its mismatch is 0.07 m/s, see the docstring). ``guarantee``: the robust safe designs and a
#: nominal one for contrast (on the rate model, also the plain double integrator's robust safe
#: LQR on the same runs, and the nominal IC with the commands' reference 0).
STUDIES = {
    "rate": dict(
        margin=0.05,
        fit_filtered=True,
        guarantee=(
            "LQR robust safe",
            "LQR nominal",
            "LQR robust safe (double integrator)",
            "IC robust safe",
            "eIC robust safe",
            "IC nominal",
            ZERO_COMMAND,
        ),
        meta=(("rate_limit", q.RATE_LIMIT),),
    ),
    "double_integrator": dict(
        margin=0.0,
        fit_filtered=False,
        guarantee=("IC robust safe", "eIC robust safe", "LQR robust safe", "IC nominal"),
        meta=(),
    ),
}

#: The report's texts that differ per design model.
TEXTS = {
    "rate": dict(
        mismatch_of="rate model",
        cost="J: cost (1) of the run on the rate model's coordinates (y, v_y, a_y, z, v_z, a_z: positions, speeds and the "
        "commanded accelerations, the commands' reference the reference's own acceleration), Q = diag(1, 0.05, 2e-3), "
        "R = 1e-3 on the commands' change, per axis (`icjax.quadrotor.RATE_COST`).",
        error_of="design model",
        sizing="taken out exactly (`e - G w`), on the rate model (`icjax.quadrotor.rate_integrator`). W per axis = 1.5 x "
        "the largest |e| over the robust laws (IC, eIC, LQR designed for W) with and without their filter + the "
        "gusts' bound (dt^2/2, dt) x 1 m/s^2 = (5e-5 m, 0.01 m/s); W is zero on the command (known exactly).",
        committed="RATE_HALF_WIDTHS",
        family="5 waypoints up to 5 cm from the walls",
        guarantee=" (the row marked double integrator: the plain model's design on the same runs, its own W; the row marked "
        "command reference 0: the nominal IC on the same runs with the commands' reference 0, "
        '`quadrotor.rate_reference(command="zero")`, not a trajectory of the model). J: cost (1) on the '
        "rate model's coordinates (`icjax.quadrotor.RATE_COST`, the commands' reference the reference's acceleration; "
        "the double integrator's row on its own, `VEHICLE_COST`, which weighs the command itself, and the zero "
        "command's row on its reference: neither compares with the others). Max pivots: the most pivots of "
        "the active set in one step, the two axes' LPs together (the C step's worst case counts 32 per LP).",
    ),
    "double_integrator": dict(
        mismatch_of="double integrators",
        cost="J: cost (1) of the run on the vehicle's outputs, Q = diag(1, 0.05), R = 2e-3 per axis.",
        error_of="double integrators",
        sizing="taken out exactly (`e - B w`). W per axis = 1.5 x the largest |e| over the robust laws (IC, eIC, LQR "
        "designed for W, without the filter) + the gusts' bound B x 1 m/s^2 = (5e-5 m, 0.01 m/s).",
        committed="DISTURBANCE_HALF_WIDTHS",
        family="5 waypoints anywhere in the workspace, walls included",
        guarantee=".",
    ),
}


def study_of(model="double_integrator") -> Study:
    """The run's `Study` of ``model`` (a `icjax.quadrotor.DesignModel` or its name): ``"rate"``,
    the double integrator with the acceleration command as a state and its rate bounded, closed
    around the vehicle by the command integrator (`rate_plant`, `rate_output`);
    ``"double_integrator"``, the plain model around `cascade_plant` and `output`."""
    model = q.design_model(model, DT)
    plant, output = q.loop_of(model)
    return Study(model, plant=plant, output=output, **STUDIES[model.name])


def coords(study: Study, r):
    """A reference (M+1, 4) in the controllers' coordinates."""
    return np.asarray(study.model.reference(r))


def start_state(study: Study, x7):
    """A vehicle state (7,) as the plant's state of the run."""
    return np.asarray(study.model.state(x7))


def family_of(study: Study, command="acceleration", model=None, **kw):
    """The study's runs in the controllers' coordinates of ``model`` (default the study's):
    waypoints up to ``study.margin`` from the walls, at rest at both ends, with gusts; x0 the vehicle
    hovering at the first waypoint (rate model: no command yet, the commands' reference
    ``command``, `quadrotor.rate_reference`)."""
    family = icjax.references.waypoint_family(
        M=M, dt=DT, x0="plant", gusts=True, hold=(0.5, 1.0), limits=(3.0, 2.0), margin=study.margin, **kw
    )
    return (study.model if model is None else model).family(family, command)


def fmt(v, digits=4):
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return "–" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def md_table(header, rows):
    return markdown_table(header, rows, fmt)


def to_json(o):
    """numpy scalars and arrays as JSON numbers and lists."""
    return np.asarray(o).tolist()


# ------------------------------------------------------------------------------------------ designs
def all_designs(study: Study, N=M):
    """``{"IC robust safe": controller, ...}`` (decoupled, both axes) of ``study.kinds`` and the design times."""
    ctrls, times, info = {}, {}, {}
    for variant, kw in VARIANTS.items():
        t0 = time.perf_counter()
        for kind, d in q.designs(N, kinds=study.kinds, model=study.model, **kw).items():
            name = f"{KINDS[kind]} {variant}"
            ctrls[name] = d.controller
            info[name] = {
                axis: {"facets": [int(np.shape(S.g)[-1]) for S in part.sets], "scales": [float(s) for s in part.scales]}
                for axis, part in (("lateral", d.lateral), ("vertical", d.vertical))
            }
        times[variant] = time.perf_counter() - t0
    return ctrls, times, info


# ------------------------------------------------------------------------------------------ sizing
def named_designs(study: Study, variant: str, N=M, **kw) -> dict:
    """``{"IC <variant>": controller, ...}`` of ``study.kinds`` (decoupled, both axes; `icjax.quadrotor.designs` with ``kw``)."""
    return {f"{KINDS[k]} {variant}": d.controller for k, d in q.designs(N, kinds=study.kinds, model=study.model, **kw).items()}


def sizing(out: Path, res: Results, study: Study, runs: int, seed: int):
    """W from the robust laws' loops (without the filter; with it too where ``study.fit_filtered``)
    on runs disjoint from the study's (`icjax.quadrotor.mismatch_box`), the nominal laws' for contrast."""
    model = study.model
    laws = named_designs(study, "robust law", safe=False, robust=True)
    filtered = named_designs(study, "robust safe", safe=True, robust=True) if study.fit_filtered else {}
    nominal = named_designs(study, "nominal", safe=False, robust=False)
    family = family_of(study)
    key = seed + 1000  # runs disjoint from the study's (key = seed)
    fit = q.mismatch_box({**laws, **filtered}, family, runs, key=key, margin=1.5, gust_bound=1.0, model=model, errors=True)
    errors = dict(fit.errors)
    for name, c in tqdm(nominal.items(), desc="sizing W (mismatch of the nominal laws)"):
        errors[name] = q.mismatch(c, family, runs, key=key, model=model)
    peaks = {name: np.max(np.abs(e), axis=(0, 1)) for name, e in errors.items()}
    gust = q.gust_half_widths(1.0, DT)
    fitted = fit.half_widths
    committed = {axis: q.disturbance_sets(model=model)[axis].box_bounds()[1][:2] for axis in q.AXES}
    covered = {axis: bool(np.all(fitted[axis] <= committed[axis] + 1e-12)) for axis in q.AXES}
    quant = {name: np.percentile(np.abs(e), [99.0, 99.99], axis=(0, 1)) for name, e in errors.items()}
    data = {
        "runs": runs,
        "key": key,
        "margin": 1.5,
        "gust_half_widths": gust,
        "fitted": fitted,
        "committed": committed,
        "covered": covered,
        "peaks": peaks,
        "p99": {n: v[0] for n, v in quant.items()},
        "p99.99": {n: v[1] for n, v in quant.items()},
    }
    pv = model.pv_index()  # (y, v_y, z, v_z); the rate model's e is 0 on the commands
    rows = [[name, *peaks[name][pv], *quant[name][1][pv]] for name in errors]
    text = TEXTS[model.name]
    md = [
        f"# Sizing W: one-step mismatch of the {text['mismatch_of']} on the vehicle",
        "",
        f"{runs} runs per controller of the study's family (key {key}: disjoint from the Monte Carlo's), gusts " + text["sizing"],
        "",
    ]
    md += md_table(
        [
            "loop",
            "max e_y [m]",
            "max e_vy [m/s]",
            "max e_z [m]",
            "max e_vz [m/s]",
            "p99.99 e_y",
            "p99.99 e_vy",
            "p99.99 e_z",
            "p99.99 e_vz",
        ],
        rows,
    )
    md += [""] + md_table(
        [
            "axis",
            "fitted half-widths (p [m], v [m/s])",
            "committed " + text["committed"],
            "covered",
        ],
        [
            [a, f"({fitted[a][0]:.3g}, {fitted[a][1]:.3g})", f"({committed[a][0]:.3g}, {committed[a][1]:.3g})", covered[a]]
            for a in q.AXES
        ],
    )
    (out / "sizing.md").write_text("\n".join(md) + "\n")
    res.put("sizing", data, "sizing.json")
    # the distribution of the velocity errors per axis, with W
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, i, axis in ((axes[0], 1, "lateral"), (axes[1], pv[3], "vertical")):
        lim = max(committed[axis][1], np.max(np.abs(np.concatenate([e[..., i].ravel() for e in errors.values()])))) * 1.1
        bins = np.linspace(-lim, lim, 121)
        for name, e in errors.items():
            ax.hist(e[..., i].ravel(), bins=bins, histtype="step", log=True, label=name)
        for s in (-1, 1):
            ax.axvline(s * committed[axis][1], color="k", ls="--", lw=1)
            ax.axvline(s * (committed[axis][1] - gust[1]), color="0.5", ls=":", lw=1)
        ax.set_xlabel(f"one-step error of v ({axis}) [m/s], gusts removed")
        ax.set_title(f"{axis}: W (dashed), W less the gust term (dotted)")
    axes[0].set_ylabel("steps")
    axes[1].legend(fontsize="x-small")
    save_figure(fig, out / "mismatch.png")
    return data


# ------------------------------------------------------------------------------------------ eIC study
def eic_study(out: Path, res: Results, quick: bool):
    """The issue's lateral axis on the linear model: IC vs eIC per branch, eIC's middle swept."""
    Qh, Rh = np.diag([1.0, 0.05]), np.array([[2e-3]])
    Ql, Rl = 0.05 * np.diag([1 / 4, 1 / 25]), np.array([[0.2]])
    lat = q.axis_problems(N=800, Q=Qh, R=Rh)[0]
    k = np.arange(601)
    refs = {
        "step 1.5 m at 1 s": icjax.references.crazyflie_step(600)[:, :2],
        "sine 1.6 m, 0.25 Hz": np.stack(
            [1.6 * np.sin(2 * np.pi * 0.25 * k * DT), 1.6 * 2 * np.pi * 0.25 * np.cos(2 * np.pi * 0.25 * k * DT)], axis=1
        ),
    }
    mids = {"(Q, 10R)": 10.0, "(Q, 3R)": 3.0, "(Q, 2R)": 2.0, "(Q, 1.5R)": 1.5}
    if quick:
        mids = {"(Q, 10R)": 10.0}
    ctrls = {
        "IC safe": icjax.design_ic(lat, high=(Qh, Rh), low=(Ql, Rl), safe=True),
        "LQR safe": icjax.design_lqr(lat, law=(Qh, Rh), low=(Ql, Rl), safe=True),
    }
    for name, f in tqdm(mids.items(), desc="eIC middle weights"):
        ctrls[f"eIC safe, mid {name}"] = icjax.design_eic(lat, high=(Qh, Rh), mid=(Qh, f * Rh), low=(Ql, Rl), safe=True)
    rows, data = [], {}
    for ref_name, r in refs.items():
        for name, c in ctrls.items():
            tr = icjax.simulate(c, np.zeros(2), r)
            J = float(icjax.summarize(tr, r, lat).cost)
            br = branch_costs(tr, r, lat, c)
            data[f"{ref_name}|{name}"] = {"J": J, "branches": br, "scales": [float(s) for s in getattr(c, "scales", ())]}
            rows.append(
                [
                    ref_name,
                    name,
                    J,
                    ", ".join(f"{b}: {n} steps, {s:.1f}" for b, (n, s) in br.items()),
                    " / ".join(f"{float(s):.2f}" for s in c.scales),
                ]
            )
    md = [
        "# eIC: which branch and which law cost it",
        "",
        "One lateral axis on the linear model (double integrator, 0.01 s, |p| <= 2, |v| <= 5, |a| <= 5), N = 800, "
        "600 steps from rest; cost and high gain (diag(1, 0.05), 2e-3), low gain (0.05 diag(1/4, 1/25), 0.2). "
        "Branches of the chain law per step: Omega_o (high gain, c = 0), the Omega_s-Omega_o interpolation, the "
        "Omega_v-Omega_s interpolation (IC: Omega_v-Omega_o); each with its steps and its share of J.",
        "",
    ]
    md += md_table(
        ["reference", "controller", "J", "branches (steps, stage cost)", "set scales (Omega_v / Omega_s / Omega_o)"], rows
    )
    (out / "eic.md").write_text("\n".join(md) + "\n")
    res.put("eic", data, "eic.json")
    return data, md


def branch_costs(tr, r, problem, ctrl):
    """Per branch of the chain law: (steps, sum of stage costs). The branch of a step is its
    deciding pair (``Trajectory.pair``) and whether it interpolated (``c > 0`` on that pair);
    ``c = 0`` on the deciding pair only happens on the innermost one (``x - r`` in ``Omega_o``:
    the high gain alone), and the LQR (no pairs) is counted there too."""
    x, u = np.asarray(tr.x), np.asarray(tr.u)
    e = x[:-1] - r[:-1]
    stage = np.einsum("ki,ij,kj->k", e, problem.Q, e) + np.einsum("ki,ij,kj->k", u, problem.R, u)
    infeasible = (np.asarray(tr.status) & int(icjax.Status.INFEASIBLE)) != 0
    names = {0: (), 1: ("Omega_v-Omega_o",), 2: ("Omega_v-Omega_s", "Omega_s-Omega_o")}[len(ctrl.pairs)]
    pair, c = np.maximum(np.asarray(tr.pair, int), 0), np.asarray(tr.c).reshape(len(stage), -1)
    c_pair = np.take_along_axis(c, pair[:, None], axis=1)[:, 0]
    labels = np.array([f"{n} interpolation" for n in names] or ["Omega_o (high gain)"])
    br = np.where(c_pair > 0, labels[pair], "Omega_o (high gain)")
    br = np.where(infeasible, "infeasible (low-gain fallback)", br)
    return {b: (int(np.sum(br == b)), float(stage[br == b].sum())) for b in dict.fromkeys(br)}


# ------------------------------------------------------------------------------------------ scenarios
def thrust_roll_ref(u):
    F, phi_ref = jax.vmap(q.thrust_and_roll)(jnp.asarray(u))
    return np.asarray(F), np.asarray(phi_ref)


def scenario_cases(study: Study) -> dict:
    """The step and the figure-eight (with gusts) in the controllers' coordinates."""
    return {
        "step": (coords(study, icjax.references.crazyflie_step(M, DT)), None),
        "figure-eight": (coords(study, icjax.references.figure_eight(M, DT)), np.asarray(q.gusts(jax.random.key(5), M))),
    }


def commands(study: Study, tr):
    """The accelerations commanded at each step (M, 2): the rate model's command integrator after
    it, or the double integrators' input."""
    return np.asarray(tr.plant_x)[1:, 7:9] if study.model.name == "rate" else np.asarray(tr.u)


def scenarios(out: Path, res: Results, study: Study, ctrls: dict, mpcs: dict):
    cases = scenario_cases(study)
    problem = next(c for n, c in ctrls.items() if n.endswith("nominal"))  # X, U, Q, R: the same for every design
    trajs, rows, data = {}, [], {}
    x0 = start_state(study, q.hover_state())
    for case, (r, w) in cases.items():
        for name, c in tqdm({**ctrls, **mpcs}.items(), desc=f"scenario {case}"):
            tr = icjax.simulate(c, x0, r, w=w, plant=study.plant, output=study.output)
            s = icjax.summarize(tr, r, problem)
            phi = np.degrees(np.abs(np.asarray(tr.plant_x)[:, 2]))
            st = np.asarray(getattr(tr, "solve_time", None)) if getattr(tr, "solve_time", None) is not None else None
            d = {
                "J": float(s.cost),
                "violation_x": float(s.violation_x),
                "violation_u": float(s.violation_u),
                "max_roll_deg": float(phi.max()),
                "filtered": int(s.filtered),
                "empty": int(s.empty),
                "infeasible": int(s.infeasible),
                "qp_failed": int(s.qp_failed),
            }
            if st is not None:
                d["solve_ms_median"] = float(np.median(st) * 1e3)
            data[f"{case}|{name}"] = d
            rows.append(
                [
                    case,
                    name,
                    d["J"],
                    d["violation_x"],
                    d["max_roll_deg"],
                    d["filtered"],
                    d["empty"],
                    d.get("solve_ms_median", float("nan")),
                ]
            )
            trajs[(case, name)] = tr
    md = [
        "# Scenarios on the vehicle (x0 = hover at the origin)",
        "",
        "The authors' step (y 0 -> 1.5 m at 1 s, z 0 -> -0.5 m at 2 s, no gusts) and a figure-eight (1.5 m x 0.75 m "
        "in 8 s, one gust draw, key 5).",
        "",
    ]
    md += md_table(
        [
            "case",
            "controller",
            "J",
            "max violation of X",
            "max |roll| [deg]",
            "filtered steps",
            "empty S(x)",
            "MPC median solve [ms]",
        ],
        rows,
    )
    (out / "scenarios.md").write_text("\n".join(md) + "\n")
    res.put("scenarios", data, "scenarios.json")
    scenario_figures(out, study, trajs, cases)
    return data


FIG_CONTROLLERS = ("IC robust safe", "eIC robust safe", "LQR robust safe", "IC nominal", "MPC N=800")


def scenario_figures(out: Path, study: Study, trajs: dict, cases: dict):
    names = [n for n in FIG_CONTROLLERS if any(k[1] == n for k in trajs)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    for ax, case in zip(axes, cases):
        r = cases[case][0]
        ax.add_patch(plt.Rectangle((-2, -1.25), 4, 2.5, fill=False, ls="--", color="0.4", label="workspace X"))
        ax.plot(r[:, 0], r[:, 3], "k:", lw=1.5, label="reference")
        for n in names:
            x = np.asarray(trajs[(case, n)].x)
            ax.plot(x[:, 0], x[:, 3], lw=1.1, label=n)
        ax.set_xlim(-2.2, 2.2)
        ax.set_ylim(-1.4, 1.4)
        ax.set_aspect("equal")
        ax.set_xlabel("y [m]")
        ax.set_ylabel("z [m]")
        ax.set_title(f"{case}: path in the y-z plane")
    axes[1].legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    save_figure(fig, out / "path_yz.png")
    t = DT * np.arange(M + 1)
    for case, tag in (("step", "step"), ("figure-eight", "eight")):
        r = cases[case][0]
        fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
        axes[0].plot(t, r[:, 0], "k:", lw=1.5, label="reference")
        axes[1].plot(t, r[:, 3], "k:", lw=1.5)
        for n in names:
            tr = trajs[(case, n)]
            x, px = np.asarray(tr.x), np.asarray(tr.plant_x)
            F, _ = thrust_roll_ref(commands(study, tr))
            (line,) = axes[0].plot(t, x[:, 0], lw=1, label=n)
            axes[1].plot(t, x[:, 3], lw=1, color=line.get_color())
            axes[2].plot(t, np.degrees(px[:, 2]), lw=1, color=line.get_color())
            axes[3].step(t[:-1], F, where="post", lw=1, color=line.get_color())
        for ax, lim in ((axes[0], 2.0), (axes[1], 1.25)):
            ax.axhline(lim, color="0.5", ls="--", lw=0.8)
            ax.axhline(-lim, color="0.5", ls="--", lw=0.8)
        for s in (-1, 1):
            axes[2].axhline(s * 30, color="0.5", ls="--", lw=0.8)
        axes[3].axhline(q.CrazyflieParams().thrust_max, color="0.5", ls="--", lw=0.8)
        axes[3].axhline(q.CrazyflieParams().mass * q.CrazyflieParams().g, color="0.7", ls=":", lw=0.8)
        axes[0].set_ylabel("y [m]")
        axes[1].set_ylabel("z [m]")
        axes[2].set_ylabel("roll [deg]")
        axes[3].set_ylabel("thrust F [N]")
        axes[3].set_xlabel("t [s]")
        axes[0].set_title(
            f"{case} on the vehicle: position, roll (clip of the reference +-30 deg), thrust (max 0.6 N, hover dotted)"
        )
        axes[0].legend(fontsize="x-small", ncol=2)
        save_figure(fig, out / f"signals_{tag}.png")


# ------------------------------------------------------------------------------------------ compute
def jax_step_us(ctrl, x0, refs, repeats: int = 3) -> float:
    """Microseconds per controller step of a batched closed loop on the controller's own model
    (no plant: the controller's cost), the controller compiled in."""
    run = jax.jit(lambda x0, r: icjax.simulate_batch(ctrl, x0, r).u)
    run(x0, refs).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(x0, refs).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return best / (refs.shape[0] * (refs.shape[1] - 1)) * 1e6


HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "ctrl.h"
typedef ctrl_real T;
#define M 800
#define REPEATS %(repeats)d
/* the authors' step on the design model (NXA states per axis at 0.01 s: p, v and, on the rate model, the
 * command a, whose change is the input): y 1.5 m at 1 s, z -0.5 m at 2 s */
#define NXA %(nxa)d
static T ref_at(int k, int i) { if (k > M) return 0; if (i == 0) return k >= 100 ? (T)1.5 : 0; if (i == NXA) return k >= 200 ? (T)-0.5 : 0; return 0; }
int main(void)
{
    static T preview[(CTRL_NP + 1) * 2 * NXA];
    double times[REPEATS], sink = 0;
    int k, rep, l, i;
    for (rep = 0; rep < REPEATS; ++rep) {
        T x[2 * NXA] = {0}, u[2];
        double ns = 0;
        for (k = 0; k < M; ++k) {
            struct timespec t0, t1;
            for (l = 0; l <= CTRL_NP; ++l) for (i = 0; i < 2 * NXA; ++i) preview[l * 2 * NXA + i] = ref_at(k + l, i);
            clock_gettime(CLOCK_MONOTONIC, &t0);
            ctrl_step(x, preview, u);
            clock_gettime(CLOCK_MONOTONIC, &t1);
            ns += (t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec);
            for (i = 0; i < 2; ++i) {
                T a = NXA == 3 ? x[NXA * i + 2] + u[i] : u[i];
                x[NXA * i] += (T)0.01 * x[NXA * i + 1] + (T)5e-5 * a;
                x[NXA * i + 1] += (T)0.01 * a;
                if (NXA == 3) x[NXA * i + NXA - 1] = a;
            }
            sink += u[0];
        }
        times[rep] = ns / M;
    }
    for (rep = 0; rep < REPEATS; ++rep) printf("%%.3f\n", times[rep]);
    fprintf(stderr, "%%g\n", sink);
    return 0;
}
"""


def c_step_ns(ctrl, model: q.DesignModel, repeats: int, workdir: Path) -> dict:
    """The generated C step (double) on the host, the authors' step on ``model`` as the loop:
    `icjax.reporting.c_step_ns`."""
    return host_c_step_ns(ctrl, "double", repeats, workdir, HARNESS.replace("%(nxa)d", str(model.n)))


# ------------------------------------------------------------------------------------------ Monte Carlo
def mc_row(name, res, base=None, n_base=0):
    t = res.table()
    ext = res.extra
    row = {
        "controller": name,
        "runs": t["runs"],
        "mean J": t["mean J"],
        "p99 J": t["p99 J"],
        "runs violating X or U": t["runs violating X or U"],
        "max violation of X": t["max violation of X"],
        "runs with empty S(x)": t["runs with empty S(x)"],
        "runs with filtered steps": t["runs with filtered steps"],
        "runs with infeasible steps": t["runs with infeasible steps"],
        "runs with QP failures": t["runs with QP failures"],
        "seconds": res.seconds,
    }
    if "W" in ext:
        row["runs with e outside W"] = int(np.sum(ext["W"][:, 0] > 0))
        row["steps with e outside W"] = int(np.sum(ext["W"][:, 1]))
        row["max roll [deg]"] = float(np.max(ext["roll"]))
        row["max pivots"] = int(np.max(ext["pivots"])) if "pivots" in ext else 0
        inside = ext["W"][:, 0] <= 0  # the guarantee's premise held all run long
        violating = np.asarray(res.summary.violating())  # the tolerance of res.table()
        row["violating runs with e inside W"] = int(np.sum(violating & inside))
    if base is not None and n_base:
        row["J / J_MPC"] = float(np.mean(np.asarray(res.summary.cost)[:n_base] / base[:n_base]))
    return row


# ------------------------------------------------------------------------------------------ main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/crazyflie"))
    ap.add_argument("--runs", type=int, default=None, help="Monte Carlo runs per JAX controller (default 10^5, quick 512)")
    ap.add_argument(
        "--runs-others",
        type=int,
        default=None,
        help="Monte Carlo runs of the nominal and safe variants except IC nominal (default runs / 10)",
    )
    ap.add_argument(
        "--mpc",
        type=int,
        default=None,
        help="MPC runs at N = 100 (nominal, tightened): the first of the same runs (default 100, quick 2)",
    )
    ap.add_argument("--mpc-long", type=int, default=None, help="MPC runs at N = 200, 400, 800 (default 20, quick 1)")
    ap.add_argument("--sizing-runs", type=int, default=None, help="runs per controller for sizing W (default 1024, quick 64)")
    ap.add_argument(
        "--sweep-runs", type=int, default=None, help="runs per preview length for the JAX controllers (default 2048, quick 256)"
    )
    ap.add_argument(
        "--bench-batch", type=int, default=None, help="closed loops per batch of the JAX step timing (default 4096, quick 512)"
    )
    ap.add_argument(
        "--horizons",
        type=int,
        nargs="+",
        default=None,
        help="the MPCs' horizons N (default 100 200 400 800; the tightened MPC at those of 100 and 800 among them)",
    )
    ap.add_argument(
        "--previews",
        type=int,
        nargs="+",
        default=None,
        help="the preview sweep's lengths N (default 25 50 100 200 400 800, quick 50 800)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--kinds",
        nargs="+",
        choices=tuple(KINDS),
        default=tuple(KINDS),
        help="the controller kinds (default all three; the eIC study runs where eic is one)",
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--guarantee-runs",
        type=int,
        default=None,
        help="only the Monte Carlo of the robust safe designs and IC nominal at this many runs "
        "(monte_carlo_guarantee.{json,md}; checkpointed), then the report again",
    )
    ap.add_argument(
        "--guarantee-runs-interpolating",
        type=int,
        default=None,
        help="with --guarantee-runs: runs of IC and eIC (the active set on the rate model costs 40 min per 10^5 runs on 2 "
        "cores; default the same)",
    )
    ap.add_argument(
        "--guarantee-runs-contrast",
        type=int,
        default=None,
        help="with --guarantee-runs: runs of the nominal IC (the contrast, which only has to show that it leaves X; "
        "default the same as IC's)",
    )
    ap.add_argument(
        "--model",
        choices=q.MODELS,
        default="double_integrator",
        help="the design model per axis (icjax.quadrotor.vehicle_problems): the double integrator of the study "
        "committed first (default, its results in results/crazyflie), or the rate model, whose robust designs hold "
        "on the vehicle (results/crazyflie/rate)",
    )
    ap.add_argument("--sweep-only", action="store_true", help="the preview sweep and the MPC's solve times again")
    ap.add_argument("--report-only", action="store_true", help="write crazyflie.md again from results.json")
    args = ap.parse_args(argv)
    study = study_of(args.model)._replace(kinds=tuple(k for k in KINDS if k in args.kinds))
    model = study.model
    quick = args.quick
    runs = args.runs or (512 if quick else 100_000)
    runs_others = args.runs_others or max(runs // 10, 1)
    n_mpc = args.mpc if args.mpc is not None else (2 if quick else 100)
    n_long = args.mpc_long if args.mpc_long is not None else (1 if quick else 20)
    n_size = args.sizing_runs or (64 if quick else 1024)
    n_sweep = args.sweep_runs or (256 if quick else 2048)
    horizons = tuple(args.horizons or (100, 200, 400, 800))
    previews = tuple(args.previews or ((25, 50, 100, 200, 400, 800) if not quick else (50, 800)))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    meta = {
        "command": " ".join(["python", *(sys.argv if argv is None else ["experiments/crazyflie.py", *argv])]),
        "machine": machine(),
        "devices": len(jax.devices()),
        "runs": runs,
        "runs_others": runs_others,
        "mpc_runs": n_mpc,
        "mpc_long_runs": n_long,
        "sizing_runs": n_size,
        "sweep_runs": n_sweep,
        "seed": args.seed,
        "quick": quick,
        "model": model.name,
        "kinds": list(study.kinds),
        **dict(study.meta),
        "waypoint_margin": study.margin,
        "weights": {a: {k: [np.asarray(m).tolist() for m in v] for k, v in model.weights[a].items()} for a in q.AXES},
        "acceleration": q.ACCELERATION,
        "W_half_widths": model.half_widths,
    }
    if args.sweep_only:
        sweep_only(out, study, n_sweep, args.seed, meta)
        return
    if args.report_only:
        write_report(out, study, json.loads((out / "results.json").read_text()))
        return
    if args.guarantee_runs:
        guarantee_study(
            out, study, args.guarantee_runs, args.seed, meta, args.guarantee_runs_interpolating, args.guarantee_runs_contrast
        )
        if (out / "results.json").exists():
            write_report(out, study, json.loads((out / "results.json").read_text()))
        return
    res = Results(out, meta, indent=1)
    timing = {}

    # 1. designs and W
    t0 = time.perf_counter()
    ctrls, design_times, design_info = all_designs(study)
    res.put("designs", {"seconds": design_times, "sets": design_info}, "designs.json")
    size = sizing(out, res, study, n_size, args.seed)
    timing["designs + sizing"] = time.perf_counter() - t0
    print(
        f"designs {design_times}; W fitted {size['fitted']} committed {size['committed']} covered {size['covered']}", flush=True
    )

    # 2. eIC
    t0 = time.perf_counter()
    if "eic" in study.kinds:
        eic_study(out, res, quick)
    timing["eIC study"] = time.perf_counter() - t0

    # MPCs: icjax.MPC(problem) with its defaults, per N; the tightened one where W allows it
    mpcs, mpc_info = {}, {}

    def choice(m):
        return {"solver": m.solver, "formulation": m.formulation, "choice": m.choice, "warm_start": m.warm_start}

    for N in horizons:
        mpcs[f"MPC N={N}"] = q.mpc(N, model=model)
        mpc_info[f"MPC N={N}"] = choice(mpcs[f"MPC N={N}"])
    for N in (n for n in (100, 800) if n in horizons):
        try:
            mpcs[f"MPC tightened N={N}"] = q.mpc(N, tighten=True, model=model)
            mpc_info[f"MPC tightened N={N}"] = choice(mpcs[f"MPC tightened N={N}"])
        except ValueError as err:
            mpc_info[f"MPC tightened N={N}"] = {"infeasible": str(err)}
    res.put("mpc", mpc_info)

    # 3. scenarios
    t0 = time.perf_counter()
    scenarios(out, res, study, ctrls, {k: v for k, v in mpcs.items() if quick is False or k in ("MPC N=100", "MPC N=800")})
    timing["scenarios"] = time.perf_counter() - t0

    # 4. compute per step: JAX batched (controller + linear model), C on the host
    t0 = time.perf_counter()
    family = family_of(study)
    draw = jax.jit(jax.vmap(lambda i: family(jax.random.fold_in(jax.random.key(args.seed), i))))
    B_bench = args.bench_batch or (512 if quick else 4096)
    x0p, refs_b, _ = draw(jnp.arange(B_bench, dtype=jnp.int32))
    y0 = jax.vmap(study.output)(x0p)
    compute = {"jax_batch": B_bench, "jax_us": {}, "c_ns": {}}
    for name, c in tqdm(ctrls.items(), desc="JAX step time"):
        compute["jax_us"][name] = jax_step_us(c, y0, refs_b)
    have_cc = shutil.which("cc") is not None
    if have_cc:
        with tempfile.TemporaryDirectory() as tmp:
            for name in tqdm([n for n in ctrls if n.endswith("robust safe") or n == "IC nominal"], desc="C step time"):
                work = Path(tmp) / name.replace(" ", "_")
                compute["c_ns"][name] = c_step_ns(ctrls[name], model, 5 if quick else 50, work)
    res.put("compute", compute, "compute.json")
    timing["compute"] = time.perf_counter() - t0

    # 5. Monte Carlo, MPC first (on the first of the runs; the preview sweep uses it), the JAX controllers last
    plant = study.plant
    t0 = time.perf_counter()
    mc_mpc = {}
    long = [(f"MPC N={N}", n_long) for N in horizons if N != 100]
    for name, n in [("MPC N=100", n_mpc), ("MPC tightened N=100", n_mpc)] + long:
        if name in mpcs and n:
            mc_mpc[name] = icjax.monte_carlo(mpcs[name], family, n, key=args.seed, plant=plant, output=study.output)
            res.put("monte_carlo_mpc_partial", {k: mc_row(k, r) for k, r in mc_mpc.items()})
    timing["Monte Carlo (MPC)"] = time.perf_counter() - t0
    mpc_ms = {}  # the MPCs' solve per step on the step and figure-eight loops, then their QPs are dropped
    for N in horizons:
        st = scen_solve_times(study, mpcs.get(f"MPC N={N}")) if f"MPC N={N}" in mpcs else None
        if st is not None:
            mpc_ms[N] = st
    res.put("mpc_solve_ms", mpc_ms)
    for m in mpcs.values():
        m.clear_cache()
    del mpcs
    jax.clear_caches()

    # 6. Monte Carlo of the JAX controllers on the same runs (the robust safe ones and IC nominal on all
    #    `runs`, the others on the first `runs_others`), checkpointed: an interrupted run resumes
    t0 = time.perf_counter()
    W = q.disturbance_sets(model=model)
    hk = q.vehicle_statistics(W, model)
    mc = {}
    ckpt = out / "checkpoints"
    order = sorted(ctrls, key=lambda n: (not n.endswith("robust safe"), n != "IC nominal"))  # the guarantee first
    for name in order:
        c = ctrls[name]
        n_runs = runs if (name.endswith("robust safe") or name == "IC nominal") else runs_others
        mc[name] = icjax.monte_carlo(
            c,
            family,
            n_runs,
            key=args.seed,
            plant=plant,
            output=study.output,
            summaries=hk,
            checkpoint=None if quick else ckpt / name.replace(" ", "_"),
        )
        res.put("monte_carlo_partial", {n: mc_row(n, r) for n, r in mc.items()})
    timing["Monte Carlo (JAX)"] = time.perf_counter() - t0
    base_name = "MPC N=100" if "MPC N=100" in mc_mpc else None
    base = np.asarray(mc_mpc[base_name].summary.cost) if base_name else None
    rows = {n: mc_row(n, mc[n], base, n_mpc) for n in ctrls if n in mc}
    rows.update({n: mc_row(n, r, base, min(n_mpc, r.runs)) for n, r in mc_mpc.items()})
    # J against the MPC at N = 800 on its runs
    if "MPC N=800" in mc_mpc:
        b8 = np.asarray(mc_mpc["MPC N=800"].summary.cost)
        for n, r in {**mc, **mc_mpc}.items():
            rows[n]["J / J_MPC800"] = float(np.mean(np.asarray(r.summary.cost)[: len(b8)] / b8))
    res.put("monte_carlo", rows, "monte_carlo.json")
    mc_figures(out, mc, mc_mpc)

    # 7. preview sweep: the robust safe JAX controllers at several N against MPC at its horizons
    t0 = time.perf_counter()
    mpc_J = {N: float(np.mean(mc_mpc[f"MPC N={N}"].summary.cost[:n_long])) for N in horizons if f"MPC N={N}" in mc_mpc}
    preview_sweep(out, res, study, family, x0p[:256], refs_b[:256], previews, n_sweep, n_long, args.seed, quick, mpc_J, mpc_ms)
    timing["preview sweep"] = time.perf_counter() - t0

    # 8. the report
    timing["total"] = time.perf_counter() - t_start
    res.put("timing", timing)
    write_report(out, study, res.data)
    print((out / "crazyflie.md").read_text())


def scen_solve_times(study: Study, mpc):
    """Median and p99 of the MPC's per-step solve times over the step and the figure-eight
    closed loops on the study's plant (milliseconds), from one run of each."""
    if mpc is None:
        return None
    x0 = start_state(study, q.hover_state())
    times = []
    for r, w in scenario_cases(study).values():
        times.append(np.asarray(mpc.simulate(x0, r, w=w, plant=study.plant, output=study.output).solve_time))
    t = np.concatenate(times) * 1e3
    return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "max": float(t.max())}


def mc_figures(out: Path, mc: dict, mc_mpc: dict):
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    J = {n: np.asarray(r.summary.cost) for n, r in mc.items() if "safe" in n}
    hi = np.percentile(np.concatenate(list(J.values())), 99.5)
    plotting.plot_histograms(
        J, axes[0], bins=np.linspace(0, hi, 80), title="J over the Monte Carlo runs (safe variants)", fontsize="x-small"
    )
    if "MPC N=100" in mc_mpc:
        base = np.asarray(mc_mpc["MPC N=100"].summary.cost)
        ratios = {n: np.asarray(r.summary.cost)[: len(base)] / base for n, r in mc.items() if "robust safe" in n}
        plotting.plot_histograms(
            ratios,
            axes[1],
            bins=30,
            density=False,
            xlabel="J / J_MPC (N = 100)",
            title=f"robust safe against MPC on its {len(base)} runs",
            fontsize="x-small",
        )
    save_figure(fig, out / "hist_J.png")


def preview_figure(out: Path, sweep: dict, horizons):
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.3))
    Ns = sweep["N"]
    for name, J in sweep["J"].items():
        axes[0].plot(Ns, J, "o-", label=f"{name} ({sweep['runs']} runs)")
    for name, J in sweep.get("J_first", {}).items():
        if name == "MPC":
            ks = sorted(int(k) for k in J)
            axes[0].plot(ks, [J[k] for k in ks], "ks--", label=f"MPC (first {sweep['mpc_long_runs']} runs)")
        else:
            axes[0].plot(Ns, J, ".:", color="0.6", lw=0.8)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("preview N [steps of 0.01 s]")
    axes[0].set_ylabel("mean J on the vehicle")
    axes[0].set_title("J against the preview (dotted: the same first runs as MPC)")
    axes[0].legend(fontsize="x-small")
    for name, us in sweep["jax_us"].items():
        axes[1].plot(Ns, us, "o-", label=f"{name}: JAX batched")
    for name, ns in sweep["c_ns"].items():
        if ns:
            axes[1].plot(Ns, np.asarray(ns) / 1e3, "^--", label=f"{name}: C step (host)")
    ms = sweep.get("mpc_solve_ms", {})
    if ms:
        ks = sorted(int(k) for k in ms)
        axes[1].plot(ks, [ms[k]["median"] * 1e3 for k in ks], "ks-", label="MPC solve (median)")
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("preview / horizon N")
    axes[1].set_ylabel("compute per step [us]")
    axes[1].set_title("per-step compute against N")
    axes[1].legend(fontsize="x-small")
    save_figure(fig, out / "preview.png")


def preview_sweep(out, res, study: Study, family, x0p, refs, previews, runs, n_first, seed, quick, mpc_J, mpc_ms):
    """J (``runs`` runs of the family on the vehicle, and their first ``n_first``: the MPC's runs)
    and the compute per step (JAX batched, C on the host) of the robust safe designs against the
    preview ``N``; ``mpc_J``, ``mpc_ms``: the MPC's mean J on its runs and its solve times by N."""
    sweep = {"N": list(previews), "runs": runs, "J": {}, "J_first": {}, "jax_us": {}, "c_ns": {}, "mpc_long_runs": n_first}
    y0 = jax.vmap(study.output)(x0p)
    for kind in study.kinds:
        name = f"{KINDS[kind]} robust safe"
        for key in ("J", "J_first", "jax_us", "c_ns"):
            sweep[key][name] = []
        for N in tqdm(previews, desc=f"preview sweep {name}"):
            c = q.designs(N, kinds=(kind,), model=study.model)[kind].controller
            cost = np.asarray(
                icjax.monte_carlo(c, family, runs, key=seed, plant=study.plant, output=study.output, progress=False).summary.cost
            )
            sweep["J"][name].append(float(np.mean(cost)))
            sweep["J_first"][name].append(float(np.mean(cost[:n_first])))
            sweep["jax_us"][name].append(jax_step_us(c, y0, refs, repeats=2))
            if shutil.which("cc"):
                with tempfile.TemporaryDirectory() as tmp:
                    sweep["c_ns"][name].append(c_step_ns(c, study.model, 5 if quick else 20, Path(tmp))["ns_median"])
            res.put("preview", sweep, "preview.json")
            del c
            jax.clear_caches()  # one compiled loop per preview length and kind: keep memory flat
            gc.collect()
    sweep["J_first"]["MPC"] = mpc_J
    sweep["mpc_solve_ms"] = mpc_ms
    res.put("preview", sweep, "preview.json")
    preview_figure(out, sweep, sorted(int(k) for k in mpc_ms) or [100])
    return sweep


def sweep_only(out: Path, study: Study, runs: int, seed: int, meta: dict):
    """The preview sweep and the MPC's solve times again, into the results of a finished study."""
    res = Results(out, json.loads((out / "results.json").read_text()).get("meta", meta), indent=1)
    res.data.update({k: v for k, v in json.loads((out / "results.json").read_text()).items() if k != "meta"})
    family = family_of(study)
    draw = jax.jit(jax.vmap(lambda i: family(jax.random.fold_in(jax.random.key(seed), i))))
    x0p, refs, _ = draw(jnp.arange(256, dtype=jnp.int32))
    mc = res.data["monte_carlo"]
    n_first = res.data["meta"]["mpc_long_runs"]
    horizons = (100, 200, 400, 800)
    mpc_J = {N: mc[f"MPC N={N}"]["mean J"] for N in horizons[1:] if f"MPC N={N}" in mc}
    mpc_ms = {}
    for N in horizons:
        m = q.mpc(N, model=study.model)
        mpc_ms[N] = scen_solve_times(study, m)
        m.clear_cache()
        del m
        gc.collect()
    t0 = time.perf_counter()
    preview_sweep(out, res, study, family, x0p, refs, (25, 50, 100, 200, 400, 800), runs, n_first, seed, False, mpc_J, mpc_ms)
    res.data.setdefault("timing", {})["preview sweep"] = time.perf_counter() - t0
    res.put("timing", res.data["timing"])
    write_report(out, study, res.data)


def guarantee_study(
    out: Path, study: Study, runs: int, seed: int, meta: dict, runs_interpolating=None, runs_contrast=None
) -> dict:
    """The robust guarantee at scale: ``study.guarantee``, the robust safe designs and a nominal
    one (the contrast), on ``runs`` runs of the study's family (the same runs as the main Monte
    Carlo, extended); IC and eIC on the first ``runs_interpolating`` of them (default ``runs``),
    the nominal IC on the first ``runs_contrast`` (default IC's)."""
    model, names = study.model, study.guarantee
    ctrls = {}
    for variant in ("robust safe", "nominal"):
        for kind, d in q.designs(M, model=model, **VARIANTS[variant]).items():
            name = f"{KINDS[kind]} {variant}"
            if name in names:
                ctrls[name] = d.controller
    loops = {name: (family_of(study), study.plant, study.output, q.vehicle_statistics(model=model)) for name in names}
    di = q.DOUBLE_INTEGRATOR_MODEL
    if f"LQR robust safe ({di.name.replace('_', ' ')})" in names:  # the same runs in the double integrators' coordinates
        name = f"LQR robust safe ({di.name.replace('_', ' ')})"
        ctrls[name] = q.designs(M, kinds=("lqr",), model=di)["lqr"].controller
        loops[name] = (family_of(study, model=di), *q.loop_of(di), q.vehicle_statistics(model=di))
    if ZERO_COMMAND in names:
        ctrls[ZERO_COMMAND] = ctrls["IC nominal"]
        loops[ZERO_COMMAND] = (family_of(study, command="zero"), *loops["IC nominal"][1:])
    # a study resumed from its checkpoints keeps the computing time of the call that ran its runs
    path = out / "monte_carlo_guarantee.json"
    before = json.loads(path.read_text())["rows"] if path.exists() else {}
    rows = {}
    for name in names:
        family, plant, output, hk = loops[name]
        n_runs = runs_interpolating if (runs_interpolating and name.split()[0] in ("IC", "eIC")) else runs
        if runs_contrast and name in ("IC nominal", ZERO_COMMAND):
            n_runs = runs_contrast
        checkpoint = out / "checkpoints" / f"guarantee_{n_runs}_{name.replace(' ', '_').replace('(', '').replace(')', '')}"
        resumed = checkpoint.exists()
        r = icjax.monte_carlo(
            ctrls[name], family, n_runs, key=seed, plant=plant, output=output, summaries=hk, checkpoint=checkpoint
        )
        rows[name] = mc_row(name, r)
        if resumed and before.get(name, {}).get("runs") == r.runs:
            rows[name]["seconds"] = max(rows[name]["seconds"], before[name]["seconds"])
        data = {"meta": {**meta, "command": meta["command"]}, "rows": rows}
        (out / "monte_carlo_guarantee.json").write_text(json.dumps(data, indent=1, default=to_json))
    header = [
        "controller",
        "runs",
        "mean J",
        "p99 J",
        "runs violating X or U",
        "max violation of X",
        "runs with e outside W",
        "steps with e outside W",
        "violating runs with e inside W",
        "runs with empty S(x)",
        "max roll [deg]",
        "max pivots",
        "seconds",
    ]
    md = [
        f"# The robust guarantee on the vehicle: {runs} runs"
        + (f" ({runs_interpolating} of IC and eIC)" if runs_interpolating else ""),
        "",
        f"`{meta['command']}`, {meta['machine']['date']}",
        "",
        "The study's family ("
        + TEXTS[model.name]["family"]
        + ", 3 m/s, 2 m/s^2, at rest 0.5 s before and 1 s after, gusts up to 1 m/s^2; key 0, so its first runs are the "
        f"main Monte Carlo's), on the nonlinear cascade; the designs on the {model.name.replace('_', ' ')} model"
        + TEXTS[model.name]["guarantee"],
        "",
    ]
    md += md_table(
        header, [[r.get(h, np.nan) for h in header[:1]] + [r.get(h, np.nan) for h in header[1:]] for r in rows.values()]
    )
    (out / "monte_carlo_guarantee.md").write_text("\n".join(md) + "\n")
    return rows


def findings(data: dict) -> list:
    """Sentences computed from the results (the narrative lives in the docs and the README)."""
    mc, comp, sweep = data["monte_carlo"], data["compute"], data.get("preview", {})
    jax_rows = {n: r for n, r in mc.items() if not n.startswith("MPC")}
    safe_ok = {n: r for n, r in jax_rows.items() if r["runs violating X or U"] == 0}
    out = []
    viol = {n: r["runs violating X or U"] for n, r in jax_rows.items()}
    out.append("- Runs violating X or U: " + ", ".join(f"{n} {v} of {jax_rows[n]['runs']}" for n, v in viol.items()) + ".")
    full = max(r["runs"] for r in jax_rows.values())
    safe_ok = {n: r for n, r in safe_ok.items() if r["runs"] == full}  # one set of runs: the means compare
    if safe_ok:
        best = min(safe_ok, key=lambda n: safe_ok[n]["mean J"])
        out.append(
            f"- Lowest mean J without a violating run, over the {full} runs: **{best}** ({safe_ok[best]['mean J']:.4g}); "
            + ", ".join(f"{n} {r['mean J']:.4g}" for n, r in safe_ok.items() if n != best)
            + "."
        )
    for n, key in (("MPC N=100", "J / J_MPC"), ("MPC N=800", "J / J_MPC800")):
        if n in mc:
            out.append(
                f"- {n}: mean J {mc[n]['mean J']:.4g} on its {mc[n]['runs']} runs; J / J_{n.replace(' ', '_')} of the "
                "robust safe JAX controllers on the same runs: "
                + ", ".join(f"{k} {r.get(key, float('nan')):.3g}" for k, r in jax_rows.items() if "robust safe" in k)
                + "."
            )
    ms = sweep.get("mpc_solve_ms") or data.get("mpc_solve_ms", {})
    m800 = ms.get(800, ms.get("800"))
    if m800:
        c = comp["c_ns"].get("IC robust safe", {}).get("ns_median")
        j = comp["jax_us"].get("IC robust safe")
        out.append(
            f"- Compute per step at N = 800: MPC median solve {m800['median']:.3g} ms (p99 {m800['p99']:.3g} ms) against "
            f"the 10 ms period; IC robust safe {j:.3g} us batched in JAX"
            + (f", {c / 1e3:.3g} us as C on the host" if c else "")
            + "."
        )
    outside = {n: r.get("runs with e outside W") for n, r in jax_rows.items() if "robust" in n}
    out.append(
        "- Runs whose one-step mismatch left W (robust safe): "
        + ", ".join(f"{n} {v}" for n, v in outside.items())
        + (
            ": none, the guarantee's premise held on every run."
            if not any(outside.values())
            else ": the guarantee holds where e stays in W; beyond it the margin of the sets did the rest."
        )
    )
    return out


def write_report(out: Path, study: Study, data: dict):
    text = TEXTS[study.model.name]
    meta, mc, comp, scen = data["meta"], data["monte_carlo"], data["compute"], data["scenarios"]
    sweep = data.get("preview", {})  # absent where the preview sweep did not run (yet)
    mpc_ms = sweep.get("mpc_solve_ms") or data.get("mpc_solve_ms", {})
    lines = [
        "# The Crazyflie 2.x: IC as the outer loop of the cascade, on the nonlinear vehicle",
        "",
        f"Command: `{meta['command']}`  ",
        *(
            [f"The robust designs at scale: `{json.loads(g.read_text())['meta']['command']}`  "]
            if (g := out / "monte_carlo_guarantee.json").exists()
            else []
        ),
        "The preview sweep alone: the same command with `--sweep-only` (it reads results.json)  ",
        f"Machine: {meta['machine']['platform']}, {meta['machine']['cpus']} CPUs ({meta['devices']} JAX CPU devices), "
        f"JAX {meta['machine']['jax']}  ",
        f"Date: {meta['machine']['date']}"
        + (f"; {', '.join(f'{k} {v / 60:.1f}' for k, v in data['timing'].items())} min" if data.get("timing") else ""),
        "",
    ]
    header = [
        "controller",
        "J step",
        "J figure-eight",
        "MC mean J",
        "J / J_MPC (N=100)",
        "runs violating X or U",
        "runs with e outside W",
        "max roll [deg]",
        "JAX batched [us/step]",
        "C step [us]",
        "MPC solve median [ms]",
    ]
    rows = []
    for name, r in mc.items():
        N = int(name.split("N=")[1]) if "N=" in name else None
        c_ns = comp["c_ns"].get(name, {}).get("ns_median")
        rows.append(
            [
                name,
                scen.get(f"step|{name}", {}).get("J", np.nan),
                scen.get(f"figure-eight|{name}", {}).get("J", np.nan),
                r["mean J"] if r["runs"] == meta["runs"] else f"{r['mean J']:.4g} ({r['runs']} runs)",
                r.get("J / J_MPC", np.nan),
                f"{r['runs violating X or U']} / {r['runs']}",
                r.get("runs with e outside W", "–"),
                r.get("max roll [deg]", np.nan),
                comp["jax_us"].get(name, np.nan),
                np.nan if c_ns is None else c_ns / 1e3,
                mpc_ms.get(N, mpc_ms.get(str(N), {})).get("median", np.nan) if N and "tightened" not in name else np.nan,
            ]
        )
    lines += ["## The table", ""] + md_table(header, rows) + [""]
    lines += [
        text["cost"] + " J / J_MPC: mean over "
        "the MPC's runs (the first of the same runs). Runs with e outside W: runs where the one-step error of the "
        f"{text['error_of']} (the cascade's mismatch plus the gust) left the robust designs' W at least once: there the "
        "robust guarantee's premise failed and only the sets' margin kept X. JAX batched: one controller step of "
        f"a batch of {comp['jax_batch']} closed loops on the design model (CPU). C step: the generated double-precision "
        "C on the host (`cc -O2`), the authors' step. MPC: `icjax.MPC` per axis with its defaults "
        "(`icjax.quadrotor.mpc`), median solve per step over the step and figure-eight loops.",
        "",
    ]
    guarantee = out / "monte_carlo_guarantee.md"
    if guarantee.exists():  # the robust designs at scale (--guarantee-runs)
        lines += ["## " + guarantee.read_text().splitlines()[0].lstrip("# ")] + guarantee.read_text().splitlines()[1:] + [""]
    lines += ["## Findings (from the numbers above)", ""] + findings(data) + [""]
    lines += [
        "## Files",
        "",
        "`sizing.md` (W per axis), `eic.md` (where eIC loses), `scenarios.md`, `monte_carlo.json`, "
        "`preview.json`, `compute.json`; figures `path_yz.png`, `signals_step.png`, `signals_eight.png`, `hist_J.png`, "
        "`preview.png`, `mismatch.png`; the Cortex-M4F build: `embedded.md`.",
        "",
        "## Figures",
        "",
    ]
    figures = {
        "path_yz.png": "The y-z paths of the step and the figure-eight on the vehicle, with the workspace X",
        "signals_step.png": "The step: position, roll and thrust",
        "signals_eight.png": "The figure-eight (one gust draw): position, roll and thrust",
        "preview.png": "J and compute per step against the preview length N",
        "hist_J.png": "J over the Monte Carlo runs, and against MPC on its runs",
        "mismatch.png": f"The one-step mismatch of the {text['mismatch_of']} on the vehicle, with W",
    }
    lines += [f"![{text}]({name})\n" for name, text in figures.items() if (out / name).exists()]
    (out / "crazyflie.md").write_text("\n".join(lines) + "\n")
    return lines


if __name__ == "__main__":
    main()
