"""Generated C99 code: compiled with the system compiler (strict flags), loaded with ctypes, and
compared with the JAX law: closed loops, randomised states (inside and outside the domain)."""

import ctypes
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax.examples import random_plant, weights

CC = shutil.which("cc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler on this machine")
FLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]


def build(ctrl, tmp_path, precision="double", name="ctrl"):
    """Export, compile to a shared library (strict flags), load the step function."""
    out = icjax.export_c(ctrl, tmp_path, name=name, precision=precision)
    lib = tmp_path / f"lib{name}.so"
    subprocess.run(
        [CC, *FLAGS, "-shared", "-fPIC", str(out["source"]), "-o", str(lib), "-lm"], check=True, capture_output=True, text=True
    )
    T = ctypes.c_double if precision == "double" else ctypes.c_float
    step = getattr(ctypes.CDLL(str(lib)), f"{name}_step")
    step.restype = ctypes.c_int
    step.argtypes = [ctypes.POINTER(T)] * 3
    dtype = np.float64 if precision == "double" else np.float32
    m = np.shape(ctrl.B)[1]

    def call(x, preview):
        x, preview, u = (np.ascontiguousarray(a, dtype) for a in (x, preview, np.zeros(m)))
        status = step(*(a.ctypes.data_as(ctypes.POINTER(T)) for a in (x, preview, u)))
        return u, status

    return call, out


def closed_loop(call, ctrl, x0, r, dtype=np.float64):
    """The C step in a Python loop with the preview window of the DESIGN conventions."""
    N, M, n = ctrl.horizon, len(r) - 1, len(x0)
    A, B = np.asarray(ctrl.A, dtype), np.asarray(ctrl.B, dtype)
    padded = np.concatenate([r, np.zeros((N, n))]).astype(dtype)
    x, xs, us, status = np.asarray(x0, dtype), [np.asarray(x0, dtype)], [], []
    for k in range(M):
        u, s = call(x, padded[k : k + N + 1].ravel())
        x = A @ x + B @ u
        xs.append(x)
        us.append(u)
        status.append(s)
    return np.array(xs), np.array(us), np.array(status)


def _cases():
    p = icjax.paper_problem()
    yield "2d-IC", lambda safe: icjax.design_ic(p, safe=safe), icjax.references.sine(150)
    yield "2d-eIC", lambda safe: icjax.design_eic(p, safe=safe), icjax.references.step(150)
    yield "2d-LQR", lambda safe: icjax.design_lqr(p, safe=safe), icjax.references.triangle(150)
    yield "2d-eIC-as", lambda safe: icjax.design_eic(p, safe=safe, solver="active_set"), icjax.references.step(150)
    for tag, (n, m, seed) in (("3d", (3, 1, 1)), ("2in", (3, 2, 1))):
        q = random_plant(n, m, seed)
        hi, lo = weights(q)
        t = np.arange(61)
        r = np.outer(3.0 * np.sin(2 * np.pi * t / 30), np.ones(n) / np.sqrt(n))
        yield f"{tag}-IC", lambda safe, q=q, hi=hi, lo=lo: icjax.design_ic(q, high=hi, low=lo, safe=safe), r
        if tag == "3d":  # the active-set solver in C: eIC above, IC here
            yield (
                f"{tag}-IC-as",
                lambda safe, q=q, hi=hi, lo=lo: icjax.design_ic(q, high=hi, low=lo, safe=safe, solver="active_set"),
                r,
            )
        yield f"{tag}-LQR", lambda safe, q=q, hi=hi, lo=lo: icjax.design_lqr(q, law=hi, low=lo, safe=safe), r


CASES = [(f"{name}{'-safe' if safe else ''}", design, r, safe) for name, design, r in _cases() for safe in (False, True)]


@pytest.mark.slow
@pytest.mark.parametrize("name,design,r,safe", CASES, ids=[c[0] for c in CASES])
def test_c_closed_loop_equals_simulate(name, design, r, safe, tmp_path):
    """Double: inputs and states equal icjax.simulate to 1e-9, the status bits equal its flags;
    from a start near the boundary of Omega_v so that saturation and the filter act."""
    ctrl = design(safe)
    call, out = build(ctrl, tmp_path)
    x0 = 0.98 * ctrl.domain.vertices()[0]
    xs, us, status = closed_loop(call, ctrl, x0, r)
    tr = icjax.simulate(ctrl, x0, r)
    np.testing.assert_allclose(us, np.asarray(tr.u), atol=1e-9)
    np.testing.assert_allclose(xs, np.asarray(tr.x), atol=1e-9)
    np.testing.assert_array_equal(status, np.asarray(tr.status))
    assert status.any()  # something was flagged: the comparison of the bits is not vacuous
    assert out["data_bytes"] > 0 and out["operations"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["2d-IC-safe", "2d-eIC", "2in-IC-safe", "2d-eIC-as-safe", "3d-IC-as"])
def test_c_randomised_states_equal_the_jax_step(name, tmp_path):
    """Random (x, r), a third of the states outside Omega_v: the same input and status bits as
    icjax.step at k = 0 along the preview window."""
    _, design, r, safe = next(c for c in CASES if c[0] == name)
    ctrl = design(safe)
    call, _ = build(ctrl, tmp_path)
    rng = np.random.default_rng(0)
    V = ctrl.domain.vertices()
    N = ctrl.horizon
    count = 300
    inside = rng.dirichlet(np.ones(len(V)), count) @ V * rng.uniform(0.2, 1.0, (count, 1))
    beyond = V[rng.integers(0, len(V), count)] * rng.uniform(1.02, 1.5, (count, 1))  # outside: Omega_v is convex, 0 inside
    x = np.where((np.arange(count) % 3 == 0)[:, None], beyond, inside)
    refs = (rng.dirichlet(np.ones(len(V)), count) @ V)[:, None, :] * rng.uniform(0, 0.9, (count, N + 1, 1))
    jax_step = jax.jit(jax.vmap(lambda x, w: icjax.step(ctrl, icjax.init(ctrl, w), x)))
    u_jax, _, info = jax_step(jnp.asarray(x), jnp.asarray(refs))
    outside = 0
    for i in range(count):
        u, status = call(x[i], refs[i].ravel())
        np.testing.assert_allclose(u, np.asarray(u_jax[i]), atol=1e-9, err_msg=f"sample {i}")
        assert status == int(info.status[i]), (i, status, int(info.status[i]))
        outside += not bool(ctrl.domain.contains(x[i]))
    assert outside > 50 and np.any(np.asarray(info.status) & (icjax.Status.INFEASIBLE | icjax.Status.EMPTY))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["2d-IC", "2d-eIC-safe", "2in-LQR-safe"])
def test_c_float_closed_loop_cost(name, tmp_path):
    """float: J within 1e-3 (relative) of the JAX float32 closed loop."""
    _, design, r, safe = next(c for c in CASES if c[0] == name)
    ctrl = design(safe)
    call, _ = build(ctrl, tmp_path, "float")
    x0 = 0.5 * ctrl.domain.vertices()[0]
    xs, us, _ = closed_loop(call, ctrl, x0, r, np.float32)
    tr = icjax.simulate(ctrl, x0.astype(np.float32), r.astype(np.float32))
    J_c = float(icjax.tracking_cost(xs.astype(float), us.astype(float), r, ctrl.Q, ctrl.R))
    assert J_c == pytest.approx(float(icjax.tracking_cost(tr.x, tr.u, r, ctrl.Q, ctrl.R)), rel=1e-3)


def test_example_main_prints_the_paper_cost(tmp_path):
    """The generated example runs the paper's sine closed loop in C and prints J (Table I: 301.76)."""
    ctrl = icjax.design_ic(icjax.paper_problem())
    out = icjax.export_c(ctrl, tmp_path, name="ic", reference=icjax.references.sine(150))
    exe = tmp_path / "example"
    subprocess.run([CC, *FLAGS, str(out["source"]), str(out["example"]), "-o", str(exe), "-lm"], check=True)
    text = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    J = float(text.split("J = ")[1].split()[0])
    assert J == pytest.approx(301.7576, abs=1e-3)
    header = (tmp_path / "ic.h").read_text()
    assert "#define IC_NX 2" in header and "#define IC_NP 150" in header and "floating-point operations" in header


def test_bad_arguments(tmp_path):
    ctrl = icjax.design_lqr(icjax.paper_problem())
    with pytest.raises(ValueError, match="precision"):
        icjax.export_c(ctrl, tmp_path, precision="half")
    with pytest.raises(ValueError, match="C identifier"):
        icjax.export_c(ctrl, tmp_path, name="my-ctrl")
    with pytest.raises(ValueError, match="stack"):
        icjax.export_c(icjax.stack([ctrl, ctrl]), tmp_path)


def _ops_of_header(path):
    text = path.read_text()
    return int(text.split("floating-point operations")[0].split()[-1])


@pytest.fixture(scope="module")
def decoupled_parts():
    """Parts of every kind and size, and of different horizons (150, 30, 150): the paper's safe
    IC, the two-input plant's safe LQR (the filter's enumeration), the paper's eIC."""
    p = icjax.paper_problem()
    q = random_plant(3, 2, 1)
    hi, lo = weights(q)
    return [icjax.design_ic(p, safe=True), icjax.design_lqr(q, law=hi, low=lo, safe=True), icjax.design_eic(p)]


def test_c_decoupled_step_equals_the_jax_step(decoupled_parts, tmp_path):
    """One NAME_step for all parts on the concatenated x, preview and u (float64): the JAX
    step's input and status bits on random states (a third outside each part's Omega_v) and
    previews of the longest horizon; the header's operation count and data size are the
    parts' sums."""
    dec = icjax.decoupled(decoupled_parts)
    call, out = build(dec, tmp_path, name="axes")
    rng = np.random.default_rng(0)
    count, N = 200, dec.horizon
    xs, refs = [], []
    for part in decoupled_parts:
        V = part.domain.vertices()
        inside = rng.dirichlet(np.ones(len(V)), count) @ V * rng.uniform(0.2, 1.0, (count, 1))
        beyond = V[rng.integers(0, len(V), count)] * rng.uniform(1.02, 1.5, (count, 1))
        xs.append(np.where((rng.integers(0, 3, count) == 0)[:, None], beyond, inside))
        refs.append((rng.dirichlet(np.ones(len(V)), count) @ V)[:, None, :] * rng.uniform(0, 0.9, (count, N + 1, 1)))
    x, refs = np.concatenate(xs, axis=1), np.concatenate(refs, axis=2)
    u_jax, _, info = jax.jit(jax.vmap(lambda x, r: icjax.step(dec, icjax.init(dec, r), x)))(jnp.asarray(x), jnp.asarray(refs))
    for i in range(count):
        u, status = call(x[i], refs[i].ravel())
        np.testing.assert_allclose(u, np.asarray(u_jax[i]), atol=1e-9, err_msg=f"sample {i}")
        assert status == int(info.status[i]), (i, status, int(info.status[i]))
    bits = np.bitwise_or.reduce(np.asarray(info.status))
    assert bits & icjax.Status.INFEASIBLE and bits & icjax.Status.FILTERED and bits & icjax.Status.SATURATED
    parts = [icjax.export_c(p, tmp_path / f"part{j}", name=f"part{j}") for j, p in enumerate(decoupled_parts)]
    assert out["operations"] == sum(p["operations"] for p in parts) == _ops_of_header(out["header"])
    assert out["data_bytes"] == sum(p["data_bytes"] for p in parts)
    header = out["header"].read_text()
    assert "#define AXES_NX 7" in header and "#define AXES_NU 4" in header and "#define AXES_NP 150" in header
    source = out["source"].read_text()
    assert source.count("static int axes_part") == 3 and source.count("\nint axes_step(") == 1  # one public step


def test_c_decoupled_closed_loop_equals_simulate(decoupled_parts, tmp_path):
    """The C step of the decoupled controller in a closed loop on its block-diagonal model."""
    dec = icjax.decoupled(decoupled_parts[1:])  # the LQR (N = 30) and eIC (N = 150)
    call, _ = build(dec, tmp_path, name="two")
    x0 = np.concatenate([0.98 * p.domain.vertices()[0] for p in dec.parts])
    t = np.arange(61) / 60
    r = np.concatenate([np.outer(np.sin(2 * np.pi * t), 0.8 * p.domain.vertices()[1]) for p in dec.parts], axis=1)
    xs, us, status = closed_loop(call, dec, x0, r)
    tr = icjax.simulate(dec, x0, r)
    np.testing.assert_allclose(us, np.asarray(tr.u), atol=1e-9)
    np.testing.assert_allclose(xs, np.asarray(tr.x), atol=1e-9)
    np.testing.assert_array_equal(status, np.asarray(tr.status))
    assert status.any()


def test_operation_counts_by_kind(decoupled_parts, tmp_path):
    """The header states the worst-case count by kind; the kinds sum to the total, the parts'
    kinds to the decoupled controller's; the budget at 168 MHz is its cycle model."""
    from icjax._export_c import operation_counts

    dec = icjax.decoupled(decoupled_parts)
    out = icjax.export_c(dec, tmp_path, name="axes", precision="float")
    counts = out["operation_counts"]
    assert set(counts) == {"mul", "add", "div", "cmp"} and all(v > 0 for v in counts.values())
    assert sum(counts.values()) == out["operations"] == _ops_of_header(out["header"])
    parts = [operation_counts(p) for p in decoupled_parts]
    assert counts == {k: sum(p[k] for p in parts) for k in counts}
    header = out["header"].read_text()
    assert f"{counts['mul']} multiplications, {counts['add']} additions/subtractions, {counts['div']} divisions" in header
    b = icjax.embedded.operation_budget(dec, clock_hz=168e6, period_s=0.01)
    cycles = counts["mul"] * (1 + 2 * 2 + 5 / 4) + counts["add"] + 14 * counts["div"] + 2 * counts["cmp"]
    assert b.cycles == pytest.approx(cycles) and b.fraction == pytest.approx(cycles / 168e6 / 0.01)
    assert b.lower_s is None and "% of the 10 ms period" in str(b)
    with pytest.raises(ValueError, match="clock_hz"):
        icjax.embedded.operation_budget(dec, clock_hz=0)


def test_c_float_feedforward_is_compensated(tmp_path):
    """float at N = 800 (the Crazyflie's lateral axis, the saturated LQR): where the input is
    not clipped, the C input is within 2e-6 of the bound of the float64 law of the same float32
    vectors (Kahan's sum: 2.4e-7 measured); the plain running sum (icjax/_qemu's
    plain_feedforward, the export before the compensation) is off by several times that (7.6e-6)."""
    from icjax import quadrotor as q
    from icjax._qemu import plain_feedforward

    lateral, _ = q.axis_problems(N=800)
    Q, R = q.AXIS_WEIGHTS
    ctrl = icjax.design_lqr(lateral, low=(Q, 10 * R))
    rng = np.random.default_rng(3)
    count, N = 200, ctrl.horizon
    t = 0.01 * np.arange(N + 1)
    A, w, ph = rng.uniform(0.5, 1.7, count), rng.uniform(0.3, 1.5, count), rng.uniform(-np.pi, np.pi, count)
    p = A[:, None] * np.sin(w[:, None] * t + ph[:, None])
    refs = np.stack([p, A[:, None] * w[:, None] * np.cos(w[:, None] * t + ph[:, None])], axis=2).astype(np.float32)
    x = (refs[:, 0] + rng.uniform(-0.05, 0.05, (count, 2))).astype(np.float32)
    u64, _, info = jax.jit(jax.vmap(lambda x, r: icjax.step(ctrl, icjax.init(ctrl, r), x)))(
        jnp.asarray(x, float), jnp.asarray(refs, float)
    )
    free = np.asarray(info.status) == 0
    assert free.sum() > 100
    errors = {}
    for variant in ("kahan", "plain"):
        out = icjax.export_c(ctrl, tmp_path / variant, name="lat", precision="float")
        if variant == "plain":
            out["source"].write_text(plain_feedforward(out["source"].read_text()))
        lib = tmp_path / variant / "liblat.so"
        subprocess.run([CC, *FLAGS, "-shared", "-fPIC", str(out["source"]), "-o", str(lib), "-lm"], check=True)
        step = ctypes.CDLL(str(lib)).lat_step
        P = ctypes.POINTER(ctypes.c_float)
        step.argtypes, step.restype = [P] * 3, ctypes.c_int
        u = np.zeros((count, 1), np.float32)
        for i in range(count):
            xi, ri = np.ascontiguousarray(x[i]), np.ascontiguousarray(refs[i].ravel())
            step(xi.ctypes.data_as(P), ri.ctypes.data_as(P), u[i].ctypes.data_as(P))
        errors[variant] = float(np.abs(u[free, 0] - np.asarray(u64)[free, 0]).max() / 5.0)
    assert errors["kahan"] <= 2e-6 and errors["plain"] > 3 * errors["kahan"], errors
