"""Generated C99 code: compiled with the system compiler (strict flags), loaded with ctypes, and
compared with the JAX law: closed loops, randomised states (inside and outside the domain)."""

import ctypes
import dataclasses
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from icjax._export_c import OPERATION_KINDS, operation_counts
from icjax.examples import random_plant, weights

CC = shutil.which("cc")
GXX = shutil.which("g++")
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
    yield "2d-eIC-walk", lambda safe: icjax.design_eic(p, safe=safe, solver="facet_walk"), icjax.references.step(150)
    for tag, (n, m, seed) in (("3d", (3, 1, 1)), ("2in", (3, 2, 1))):
        q = random_plant(n, m, seed)
        hi, lo = weights(q)
        t = np.arange(61)
        r = np.outer(3.0 * np.sin(2 * np.pi * t / 30), np.ones(n) / np.sqrt(n))
        yield f"{tag}-IC", lambda safe, q=q, hi=hi, lo=lo: icjax.design_ic(q, high=hi, low=lo, safe=safe), r
        if tag == "3d":  # the active-set solver and the facet walk in C: eIC above, IC here
            for solver, short in (("active_set", "as"), ("facet_walk", "walk")):
                yield (
                    f"{tag}-IC-{short}",
                    lambda safe, q=q, hi=hi, lo=lo, solver=solver: icjax.design_ic(q, high=hi, low=lo, safe=safe, solver=solver),
                    r,
                )
        yield f"{tag}-LQR", lambda safe, q=q, hi=hi, lo=lo: icjax.design_lqr(q, law=hi, low=lo, safe=safe), r


CASES = [(f"{name}{'-safe' if safe else ''}", design, r, safe) for name, design, r in _cases() for safe in (False, True)]
#: the closed loops: the walk's safe variants only (its C solve is the same with and without the
#: filter; its unsafe variants run in the randomised test)
LOOPS = [c for c in CASES if not c[0].endswith("-walk")]


@pytest.mark.slow
@pytest.mark.parametrize("name,design,r,safe", LOOPS, ids=[c[0] for c in LOOPS])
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
@pytest.mark.parametrize(
    "name", ["2d-IC-safe", "2d-eIC", "2in-IC-safe", "2d-eIC-as-safe", "3d-IC-as", "3d-IC-walk-safe", "2d-eIC-walk"]
)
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
    count = 200
    x, refs = random_states(dec, count, inner=0.2)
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
    assert source.count("static int part_step(") == 1 and source.count("\nint axes_step(") == 1  # one copy of the law
    assert source.count("/* part ") == 3 and "#define NPARTS 3" in source  # one struct per part


@pytest.mark.slow  # the quick loop has the decoupled step on random states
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


@pytest.mark.slow
@pytest.mark.parametrize("opt", ["-O2", "-O3"])
def test_c_decoupled_of_every_kind_compiles(decoupled_parts, tmp_path, opt):
    """One step over parts of every kind and size (the closed form and the active set, the
    interval and the enumeration of the filter, the LQR) in both precisions, under the strict
    flags at -O2 and -O3 (whose -Wmaybe-uninitialized analyses differ)."""
    dec = icjax.decoupled([*decoupled_parts, icjax.design_eic(icjax.paper_problem(), solver="active_set", safe=True)])
    for precision in ("double", "float"):
        out = icjax.export_c(dec, tmp_path / precision, name="every", precision=precision)
        obj = str(tmp_path / precision / "every.o")
        subprocess.run([CC, *FLAGS, opt, "-c", str(out["source"]), "-o", obj], check=True, capture_output=True, text=True)
        source = out["source"].read_text()
        assert "struct closed_form {" in source and "struct active_set {" in source and "HAS_ENUMERATION 1" in source


def test_operation_counts_by_kind(decoupled_parts, tmp_path):
    """The header states the worst-case count by kind; the kinds sum to the total, the parts'
    kinds to the decoupled controller's; the budget at 168 MHz is its cycle model."""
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


#: A double that counts its operations (the kinds of icjax.operation_counts; a sign flip is
#: not one), the generated source compiled with it as T, and a main that steps through
#: (x, preview) records on stdin and prints the status, the counts and u of each.
COUNTING_MAIN = r"""
#include <stdio.h>
static long long counted[4];  /* mul, add, div, cmp */
struct Counted {
    double v;
    constexpr Counted(double v = 0) : v(v) {}  /* constexpr: the data is constant-initialised */
};
static Counted operator+(Counted a, Counted b) { ++counted[1]; return a.v + b.v; }
static Counted operator-(Counted a, Counted b) { ++counted[1]; return a.v - b.v; }
static Counted operator*(Counted a, Counted b) { ++counted[0]; return a.v * b.v; }
static Counted operator/(Counted a, Counted b) { ++counted[2]; return a.v / b.v; }
static Counted operator-(Counted a) { return -a.v; }
static Counted &operator+=(Counted &a, Counted b) { return a = a + b; }
static Counted &operator-=(Counted &a, Counted b) { return a = a - b; }
static Counted &operator*=(Counted &a, Counted b) { return a = a * b; }
static Counted &operator/=(Counted &a, Counted b) { return a = a / b; }
static bool operator<(Counted a, Counted b) { ++counted[3]; return a.v < b.v; }
static bool operator>(Counted a, Counted b) { ++counted[3]; return a.v > b.v; }
static bool operator<=(Counted a, Counted b) { ++counted[3]; return a.v <= b.v; }
static bool operator>=(Counted a, Counted b) { ++counted[3]; return a.v >= b.v; }
static bool operator==(Counted a, Counted b) { ++counted[3]; return a.v == b.v; }
static bool operator!=(Counted a, Counted b) { ++counted[3]; return a.v != b.v; }
#include "NAME.c"
int main(void)
{
    static double xs[UP_NX], rs[(UP_NP + 1) * UP_NX];
    static Counted x[UP_NX], preview[(UP_NP + 1) * UP_NX], u[UP_NU];
    while (fread(xs, sizeof xs, 1, stdin) == 1 && fread(rs, sizeof rs, 1, stdin) == 1) {
        int i, status;
        for (i = 0; i < UP_NX; ++i) x[i] = xs[i];
        for (i = 0; i < (UP_NP + 1) * UP_NX; ++i) preview[i] = rs[i];
        for (i = 0; i < 4; ++i) counted[i] = 0;
        status = NAME_step(x, preview, u);
        printf("%d %lld %lld %lld %lld", status, counted[0], counted[1], counted[2], counted[3]);
        for (i = 0; i < UP_NU; ++i) printf(" %.17g", u[i].v);
        printf("\n");
    }
    return 0;
}
"""


def counted_steps(ctrl, tmp_path, x, refs, name="ctl"):
    """The exported step compiled as C++ (g++: C99's variably modified pointers are a GNU
    extension there) with T the counting double: per record, the status, the operations by kind
    (`OPERATION_KINDS` order) and u."""
    out = icjax.export_c(ctrl, tmp_path, name=name)
    header, typedef = out["header"].read_text(), f"typedef double {name}_real;"
    assert header.count(typedef) == 1
    out["header"].write_text(header.replace(typedef, f"typedef Counted {name}_real;"))
    main = tmp_path / "counted.cpp"
    main.write_text(COUNTING_MAIN.replace("NAME", name).replace("UP_", f"{name.upper()}_"))
    exe = tmp_path / "counted"
    subprocess.run([GXX, "-std=gnu++20", "-O0", "-w", str(main), "-o", str(exe)], check=True, capture_output=True, text=True)
    records = np.concatenate([x.reshape(len(x), -1), refs.reshape(len(x), -1)], axis=1).astype(np.float64)
    text = subprocess.run([str(exe)], input=records.tobytes(), capture_output=True, check=True).stdout.decode()
    rows = np.array([[float(v) for v in line.split()] for line in text.splitlines()])
    assert len(rows) == len(x)
    return rows[:, 0].astype(int), rows[:, 1:5].astype(np.int64), rows[:, 5:]


def random_states(ctrl, count=300, seed=0, inner=0.0):
    """(x, previews) per part of ``ctrl``: a third of the states beyond the domain (there c = 1:
    the costlier side of every branch of the closed form), the rest inside (scaled by at least
    ``inner``)."""
    rng = np.random.default_rng(seed)
    parts = ctrl.parts if isinstance(ctrl, icjax.DecoupledController) else [ctrl]
    xs, refs = [], []
    for part in parts:
        V = part.domain.vertices()
        inside = rng.dirichlet(np.ones(len(V)), count) @ V * rng.uniform(inner, 1.0, (count, 1))
        beyond = V[rng.integers(0, len(V), count)] * rng.uniform(1.02, 1.5, (count, 1))
        xs.append(np.where((rng.integers(0, 3, count) == 0)[:, None], beyond, inside))
        refs.append((rng.dirichlet(np.ones(len(V)), count) @ V)[:, None, :] * rng.uniform(0, 0.9, (count, ctrl.horizon + 1, 1)))
    return np.concatenate(xs, axis=1), np.concatenate(refs, axis=2)


def unreachable(ctrl):
    """What of `operation_counts` no input reaches, for the designs whose other operations all
    occur on one input: the one-input filter's rows bound u from above (g_i > 0: two
    comparisons, not three) or not at all (g_i = 0: no division)."""
    if not ctrl.safe or np.shape(ctrl.B)[1] > 1:
        return np.zeros(4, np.int64)
    g = np.asarray(ctrl.safety.G)[:, 0]
    return np.array([0, 0, np.sum(g == 0), np.sum(g > 0)])


#: the designs whose worst case the random states reach (no chain of several pairs, no active
#: set, no enumeration of the filter's candidates): their count is the code's, exactly
EXACT = ["2d-IC", "2d-IC-safe", "2d-LQR", "2d-LQR-safe", "3d-LQR-safe", "2in-IC", "2in-LQR"]
#: the others, where the count is a bound that no state reaches: the closed form divides only on
#: the facets with den_j > tol (not on padded ones, and where the two sets touch, h_P(a_j) =
#: h_O(a_j) as on two opposite facets of 3d-IC, only on one side of the reference); an eIC chain
#: solves and blends all its pairs, but no state makes them all feasible with c > 0 (a pair's
#: c > 0 lies outside the next pair's outer set); the active set's count has every pass up to the
#: cap with its update, where a solve stops at its optimum or the cap before one; the
#: enumeration's "u itself" costs no projection, and its distances are compared only once a
#: candidate was feasible
BOUNDED = ["3d-IC", "2d-eIC-safe", "2d-eIC-as", "3d-IC-as-safe", "2in-IC-safe", "2in-LQR-safe"]


def counted_case(ctrl, tmp_path):
    """The counts of ``ctrl``'s step on `random_states` and `operation_counts` (by kind); the
    counted build computes the bits of the C build (the same law, operation for operation)."""
    x, refs = random_states(ctrl)
    status, counts, u = counted_steps(ctrl, tmp_path / "counted", x, refs)
    call, _ = build(ctrl, tmp_path / "c")
    for i in range(len(x)):
        u_c, status_c = call(x[i], refs[i].ravel())
        np.testing.assert_array_equal(u[i], u_c, err_msg=f"sample {i}")
        assert status[i] == status_c, i
    return counts, np.array([operation_counts(ctrl)[k] for k in OPERATION_KINDS])


def _case(name):
    _, design, _, safe = next(c for c in CASES if c[0] == name)
    return design(safe)


@pytest.mark.skipif(GXX is None, reason="no C++ compiler on this machine")
@pytest.mark.parametrize("name", [pytest.param(c, marks=() if c == "2d-IC-safe" else pytest.mark.slow) for c in EXACT])
def test_operation_counts_are_the_codes(name, tmp_path):
    """The generated C compiled as C++ with a real type that counts its operations: on every
    state at most `operation_counts` by kind, and on the worst of them exactly that, but for
    what `unreachable` names (designs of a fixed cost but for their branches' sides)."""
    ctrl = _case(name)
    counts, bound = counted_case(ctrl, tmp_path)
    assert np.all(counts <= bound), (counts.max(axis=0), bound)
    np.testing.assert_array_equal(counts.max(axis=0), bound - unreachable(ctrl))


@pytest.mark.slow
@pytest.mark.skipif(GXX is None, reason="no C++ compiler on this machine")
@pytest.mark.parametrize("name", BOUNDED)
def test_operation_counts_bound_the_code(name, tmp_path):
    """Chains, the active set and the enumeration (`BOUNDED`): the count bounds every state's."""
    counts, bound = counted_case(_case(name), tmp_path)
    assert np.all(counts <= bound), (counts.max(axis=0), bound)
    assert counts.max(axis=0).sum() > 0.25 * bound.sum()  # not vacuous: much of the code ran


@pytest.mark.slow
@pytest.mark.skipif(GXX is None, reason="no C++ compiler on this machine")
@pytest.mark.parametrize("name", ["3d-IC-walk-safe", "2d-eIC-walk"])
def test_operation_counts_bound_the_walk(name, tmp_path):
    """The facet walk's loops are bounded, not fixed: its count bounds every state's; on the
    states beyond the domain (no certificate, the fallback's rows) the rows, the start facets and
    the certificates' cells are counted, so much of the bound is reached; and with a cap of
    no expansion (max_evaluations = 0) the walk's part of the bound is the start facets'."""
    ctrl = _case(name)
    counts, bound = counted_case(ctrl, tmp_path)
    assert np.all(counts <= bound), (counts.max(axis=0), bound)
    assert counts.max(axis=0).sum() > 0.1 * bound.sum()  # not vacuous: the walks ran
    capped = dataclasses.replace(ctrl, pairs=tuple(dataclasses.replace(q, max_evaluations=0) for q in ctrl.pairs))
    counts_capped, bound_capped = counted_case(capped, tmp_path / "capped")
    assert np.all(counts_capped <= bound_capped) and bound_capped.sum() < bound.sum()
    assert counts_capped.max(axis=0).sum() > 0.25 * bound_capped.sum()


@pytest.mark.slow
@pytest.mark.skipif(GXX is None, reason="no C++ compiler on this machine")
def test_operation_counts_of_decoupled_parts(tmp_path):
    """A decoupled controller of exact parts (two axes, the paper's IC and the two-input LQR):
    its step counts exactly the parts' sums on its worst state."""
    p, q = icjax.paper_problem(), random_plant(3, 2, 1)
    hi, lo = weights(q)
    dec = icjax.decoupled([icjax.design_ic(p), icjax.design_lqr(q, law=hi, low=lo)])
    counts, bound = counted_case(dec, tmp_path)
    assert np.all(counts <= bound)
    np.testing.assert_array_equal(counts.max(axis=0), bound)


@pytest.mark.parametrize("precision", [pytest.param("double", marks=pytest.mark.slow), "float"])
def test_c_step_flags_a_non_finite_state_as_the_jax_step_does(precision, tmp_path):
    """Status.NON_FINITE in C: a NaN or an inf in x sets it (the JAX step's bit), a finite x
    does not; in a decoupled controller, only its part's block need hold it."""
    p = icjax.paper_problem()
    ic = icjax.design_ic(p, safe=True)
    flag = int(icjax.Status.NON_FINITE)
    preview = np.zeros((ic.horizon + 1) * 2)
    for ctrl, n, name in ((ic, 2, "one"), (icjax.decoupled([ic, icjax.design_lqr(p)]), 4, "two")):
        call, _ = build(ctrl, tmp_path, precision, name=name)
        preview = np.zeros((ctrl.horizon + 1) * n)
        assert not call(np.full(n, 0.5), preview)[1] & flag
        for bad in (np.nan, np.inf, -np.inf):
            x = np.full(n, 0.5)
            x[-1] = bad  # the last part's block
            assert call(x, preview)[1] & flag, (name, bad)
    state = icjax.init(ic, np.zeros((ic.horizon + 1, 2)))
    _, _, info = icjax.step(ic, state, jnp.array([0.5, np.nan]))
    assert int(info.status) & flag  # the same bit in JAX
