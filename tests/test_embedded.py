"""The exported controllers on the Crazyflie's processor: an STM32F405 (Cortex-M4F, 168 MHz,
single-precision FPU) emulated by QEMU (machine netduinoplus2), against the same C on the host
and the JAX law.

``icjax/_qemu/test_main.c`` generates 1000 (x, preview) vectors on the device (an integer
PRNG and +, -, *, /: no stored vectors, no libm), calls ``NAME_step`` on each and prints the
inputs and status bits as hex bit patterns; ``icjax/_qemu`` exports, builds
(``arm-none-eabi-gcc -std=c99 -O2 -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
-Wall -Wextra -Werror -pedantic``; host ``cc -std=c99 -O2 -Wall -Wextra -Werror -pedantic``),
runs and parses. Claims:

1. the program and the controller fit the STM32F405 (1 MB flash; RAM: the linker script's
   128 KB, of 192 KB with the CCM);
2. QEMU's output equals the host's bit for bit (-std=c99 keeps -ffp-contract=off: no fused
   multiply-add on either side);
3. in float the inputs are within 1e-5 of the input bound of icjax.step in float32 on the
   same vectors (read back from the host's dump), and the status bits are equal (no
   exceptions needed for these designs: max_status_mismatch = 0); the Crazyflie's two axes at
   N = 800 are also held to 1e-5 of the float64 law (the exact law of the same vectors; the
   compensated feedforward sum keeps the C there, 5e-7 where neither the clip nor the filter
   acts), which arbitrates where the float32 JAX law's own rounding (~1e-5 at N = 800) is the
   larger, and ties of the optimum that float32 resolves the other way are counted; the rate
   model's IC by the facet walk (its cells' weights solved online in float32) is held to 5e-5,
   and a vector where the C alone took the walk's fallback (float32 rounding left its walk
   without a certificate: the outer law, flagged MAX_PIVOTS) is counted, at most 1 %;
4. the step's stack, painted and scanned on the device, is within GCC's static bound
   (`icjax.embedded.footprint`, -fcallgraph-info): 216 B for the stand-in two axes, of the 1800 B the
   Crazyflie firmware gives its whole stabilizer task.

The two-axis case generates per-axis references on the device (`harness.Kinematic`): smooth
minimum-jerk trajectories through random waypoints and sines inside the workspace, within the
speed and acceleration limits of `icjax.references.waypoint_family`, holds, and the
experiment's steps; states near them (tracking errors) or anywhere in and around each axis's
domain.

QEMU does not emulate the DWT cycle counter (CYCCNT reads 0 in QEMU 7.2); the harness reports
instruction counts from SysTick under ``-icount`` instead, which are not cycles.

The tools (Debian: gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm, a host cc): the
tests skip without them, except when the environment variable CI is set (.ci/run sets it and
installs them), where a missing tool fails.
"""

import numpy as np
import pytest

import icjax
from icjax import _qemu as harness  # the QEMU bench (icjax/_qemu)
from icjax.examples import random_plant, weights

MISSING = harness.missing_tools()


@pytest.fixture(scope="module", autouse=True)
def _tools():
    if MISSING:
        message = (
            f"embedded bench: {', '.join(MISSING)} not on PATH (Debian: apt-get install gcc-arm-none-eabi "
            "libnewlib-arm-none-eabi qemu-system-arm)"
        )
        if harness.ci():
            pytest.fail(message + "; CI is set, so a missing tool fails the test")
        pytest.skip(message)


@pytest.fixture(scope="module")
def paper_ic():
    return icjax.design_ic(icjax.paper_problem(), safe=True)


def check_run(run, ctrl, tol=1e-5, tol64=None, max_ties=0, max_fallbacks=0):
    """The claims common to every design: fits, ARM == host, C == JAX; the vectors' coverage."""
    print("\n" + run.summary())
    assert run.controller.flash > 0 and run.controller.ram == 0  # static const data only, no mutable state
    assert run.elf.flash <= harness.FLASH_BYTES, run.elf
    assert run.elf.ram + run.stack_bytes <= harness.RAM_BYTES, (run.elf, run.stack_bytes)
    assert run.stack_bytes < run.arm_only["STACK"][1], "the step's stack reached the bottom of the probe"
    if run.precision == "float":  # no soft-float calls: the compiler's bound covers the whole step
        assert run.controller.external_calls == () and run.stack_bytes <= run.controller.stack, run.controller
    report = harness.compare(run, ctrl, tol=tol, tol64=tol64, max_ties=max_ties, max_fallbacks=max_fallbacks)
    print(
        f"  C vs JAX: max |u_C - u_JAX| / bound = {report['max_rel_error']:.3g}"
        + "".join(
            f", {k} {report[k]:.3g}" for k in ("max_rel_error_64", "max_rel_error_64_untied", "jax32_rel_error_64") if k in report
        )
        + "".join(f", {k} {report[k]}" for k in ("ties", "jax32_excused", "fallbacks") if k in report)
    )
    # the vectors: states inside and outside the domain, every shape of preview, flagged steps
    inside = np.asarray(ctrl.domain.contains(run.x.astype(float)))
    assert 0.2 < inside.mean() < 0.95, inside.mean()
    ended = np.all(run.preview[:, -1] == 0, axis=1)
    assert 0.1 < ended.mean() < 0.6, ended.mean()
    assert np.any(run.status == 0) and np.any(run.status & icjax.Status.SATURATED)
    assert np.any(run.status & (icjax.Status.INFEASIBLE | icjax.Status.EMPTY)) or not ctrl.pairs
    return report


@pytest.mark.slow  # QEMU: the quick loop runs no emulator
def test_safe_paper_ic_on_stm32f405(paper_ic, tmp_path):
    """The safe IC of the paper's example in float: the headline case."""
    run = harness.run_embedded(paper_ic, tmp_path, name="ic", count=1000)
    check_run(run, paper_ic)
    assert run.count == 1000 and run.N == 150
    assert np.any(run.status & icjax.Status.FILTERED)


@pytest.mark.slow
def test_safe_paper_ic_double_on_stm32f405(paper_ic, tmp_path):
    """double on the single-precision FPU (software double): still the host's bits, and the
    float64 JAX law to 1e-9."""
    run = harness.run_embedded(paper_ic, tmp_path, name="icd", precision="double", count=300)
    check_run(run, paper_ic, tol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["paper-eIC-safe", "2in-IC-safe"])
def test_other_designs_on_stm32f405(case, tmp_path):
    """An eIC (a chain of three pairs) and a two-input IC (the m = 2 projection of the filter)."""
    if case == "paper-eIC-safe":
        ctrl = icjax.design_eic(icjax.paper_problem(), safe=True)
    else:
        q = random_plant(3, 2, 1)
        hi, lo = weights(q)
        ctrl = icjax.design_ic(q, high=hi, low=lo, safe=True)
    run = harness.run_embedded(ctrl, tmp_path, name="ctrl", count=1000)
    check_run(run, ctrl)


@pytest.mark.slow
def test_crazyflie_two_axes_on_stm32f405(tmp_path):
    """The paper's application on its own processor: both axes (one crazyflie_step, N = 800,
    float; the robust safe saturated LQR of the rate model, harness.crazyflie_controller) over 1000 on-device vectors, the references smooth per axis within the workspace
    and the speed and acceleration limits of icjax.references.waypoint_family (and a sixth of
    them its step), states near them or anywhere in and around each axis's domain. ARM == host
    bit for bit; within 1e-5 of the bound of the float64 JAX law (the exact law of the same
    vectors) but at ties of the optimum that float32 resolves the other way (the float32 JAX
    law too; at most 1 % of the vectors), and of the float32 JAX law but where that law's own
    rounding is the larger (harness.compare); the status bits equal; the step's stack a few
    hundred bytes (the firmware's stabilizer task has 1800 B in all). The commands' reference
    is the reference's acceleration (icjax.quadrotor.rate_reference)."""
    ctrl, source = harness.crazyflie_controller(N=800)
    print(f"\n  design: {source}")
    axes = harness.crazyflie_axes()
    run = harness.run_embedded(ctrl, tmp_path, name="crazyflie", count=1000, kinematic=axes)
    report = check_run(run, ctrl, tol64=1e-5, max_ties=run.count // 100)
    assert (run.count, run.n, run.m, run.N) == (1000, 6, 2, 800)  # the rate model: (p, v, a) per axis
    # the references: per axis inside its workspace less the margin, within the limits (until
    # the end of the reference: zero rows after it), the velocity's steps within the acceleration
    live = ~np.all(run.preview == 0, axis=2)  # (count, N + 1)
    for (sl, part), axis in zip(harness.blocks_of(ctrl), axes):
        p, v = (run.preview[:, :, sl.start + i].astype(float) for i in (0, 1))
        # the commands' reference: the reference's acceleration (icjax.quadrotor.rate_reference)
        a = run.preview[:, :, sl.start + 2].astype(float)
        both = live[:, 1:] & live[:, :-1]
        np.testing.assert_allclose(a[:, 1:][both], (np.diff(v, axis=1) / axis.dt)[both], rtol=1e-4, atol=1e-3)
        np.testing.assert_array_equal(a[:, 0], a[:, 1])
        assert np.all(np.abs(a[:, 1:][both]) <= axis.accel * (1 + 1e-3))
        assert np.all(np.abs(p) <= axis.half_width * (1 + 1e-6)) and np.all(np.abs(v) <= axis.speed * (1 + 1e-6))
        assert np.all(np.abs(np.diff(v, axis=1))[both] <= axis.accel * axis.dt * (1 + 1e-3))
        moving = np.mean(np.any(np.abs(v) > 0.1, axis=1))
        assert 0.3 < moving < 0.9, moving  # trajectories, holds and steps
        inside = np.asarray(part.domain.contains(run.x[:, sl].astype(float)))
        assert 0.5 < inside.mean() < 0.95, inside.mean()
    assert run.stack_bytes <= 512, run.stack_bytes
    assert report["max_rel_error_64_untied"] <= 1e-5 and len(report["ties"]) <= run.count // 100
    # the costs the export states: the operation count by kind (the parts' sums) and the budget
    budget = icjax.embedded.operation_budget(ctrl, instructions=run.instructions["max"])
    assert budget.operations == run.operations and budget.fraction < 0.1 and budget.upper_s < 0.01
    print("  " + str(budget))


def test_footprint_of_a_controller(paper_ic, tmp_path):
    """icjax.embedded.footprint: export + cross-compile in one call; the stack bound of the
    float step (no soft-float calls), the double one's soft-float routines named."""
    fp = icjax.embedded.footprint(paper_ic, name="ic")
    assert fp.flash > fp.rodata > 0 and fp.ram == 0 and 0 < fp.stack < 1024 and fp.external_calls == ()
    assert fp.frames["ic_step"] <= fp.stack
    fd = icjax.embedded.footprint(paper_ic, name="icd", precision="double", workdir=tmp_path)
    assert (tmp_path / "icd.o").is_file() and fd.rodata > fp.rodata and "__aeabi_dmul" in fd.external_calls


@pytest.mark.slow
def test_rate_model_ic_by_the_facet_walk_on_stm32f405(tmp_path):
    """The rate model's two-axis robust safe IC (n = 6, 6.7k and 6.5k facets per axis) by the
    facet walk (icjax/_c/facet_walk.c: cells as vertex indices, weights solved online): it fits
    the F405 with its stack and RAM within 4 kB and its worst case within a quarter of the
    10 ms period at 168 MHz by the bench's cycle model; ARM == host; the C within 5e-5 of the
    float64 law (the online float32 cell solve; the float32 JAX law, with float64 pseudo-inverses,
    is within 1e-5), a C-only fallback (float32 rounding ending a walk without a certificate)
    on at most 1 % of the vectors."""
    from icjax import quadrotor

    ctrl = quadrotor.designs(N=100, kinds=("ic",), solver="facet_walk")["ic"].controller
    run = harness.run_embedded(ctrl, tmp_path, name="rate_ic", count=300, kinematic=harness.crazyflie_axes())
    check_run(run, ctrl, tol64=5e-5, max_ties=3, max_fallbacks=3)
    assert run.controller.ram + run.stack_bytes <= 4096, (run.controller, run.stack_bytes)
    assert icjax.embedded.operation_budget(ctrl).fraction <= 0.25
