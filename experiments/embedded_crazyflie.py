"""The Crazyflie's two-axis controller on its own processor: flash, RAM, stack, instructions and
the operation budget per step on the STM32F405 (Cortex-M4F, 168 MHz) under QEMU, and its
accuracy against the JAX law.

    python experiments/embedded_crazyflie.py --out results/crazyflie [--count 1000]

The controllers: the stand-in of icjax/_qemu (`crazyflie_controller`: safe IC
per axis at N = 800, low-gain weights (Q, 10 R)), the double integrator's robust safe IC of the
first study (`icjax.quadrotor.designs(model="double_integrator")`) and the rate model's robust
safe saturated LQR, the one the second study flies (`crazyflie_controller()`). With ``--rate``
(``--out results/crazyflie/rate``): the rate model's robust safe LQR, IC and eIC at N = 800, IC
and eIC by the facet walk (`icjax.pairs.facet_walk`), whose C solves its cells' weights online
in float32: held to 5e-5 of the float64 law (`WALK_TOL64`), and vectors where the C alone
took the walk's fallback are counted apart (at most 1 %).
Each is exported in float (`icjax.export_c`),
cross-compiled with ``arm-none-eabi-gcc -std=c99 -O2 -mcpu=cortex-m4 -mthumb
-mfpu=fpv4-sp-d16 -mfloat-abi=hard -Wall -Wextra -Werror -pedantic`` and run by the embedded
bench of the tests (icjax/_qemu: startup code, linker script, the on-device generator of the
(x, preview) vectors) under ``qemu-system-arm -machine netduinoplus2``, against the same C
built for the host and the JAX law (float32 and float64) on the same vectors. The same bench
runs the export with the plain running feedforward sum (before the compensated one) for the
accuracy comparison. Writes ``embedded.md`` and ``embedded.json`` (only those two files).

The crazyflie experiment can call `measure(controller)` with its own controller (the numbers
as a dict) and `write(runs, out, meta)`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import icjax  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
from icjax import _qemu as harness  # noqa: E402  (the QEMU bench)
from icjax.reporting import machine as base_machine  # noqa: E402
from icjax.reporting import markdown_table  # noqa: E402

CLOCK_HZ, PERIOD_S = 168e6, 0.01  # the Crazyflie 2.x's STM32F405; the position loop at 100 Hz
TASK_STACK = 3 * 150 * 4  # bytes: STABILIZER_TASK_STACKSIZE = 3 * configMINIMAL_STACK_SIZE words (see SOURCES)
SOURCES = {
    "stabilizer stack": "bitcraze/crazyflie-firmware src/config/config.h: STABILIZER_TASK_STACKSIZE "
    "(3 * configMINIMAL_STACK_SIZE), FREERTOS_MIN_STACK_SIZE 150; FreeRTOS "
    "portable/GCC/ARM_CM4F/portmacro.h: StackType_t is uint32_t (stack depths in words)",
    "position rate": "bitcraze/crazyflie-firmware src/modules/interface/stabilizer_types.h: POSITION_RATE RATE_100_HZ",
    "flash wait states": "bitcraze/crazyflie-firmware src/lib/CMSIS/STM32F4xx/Source/system_stm32f4xx.c: "
    "FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN | FLASH_ACR_LATENCY_5WS",
    "FPU cycles": "Arm Cortex-M4 Technical Reference Manual, FPU instruction timing: VADD/VSUB/VMUL 1, VDIV 14, "
    "VSQRT 14, VCMP 1 (+ VMRS 1 to branch), VLDR 2",
}


def machine() -> dict:
    """`icjax.reporting.machine` with the toolchain's versions."""
    return base_machine(
        {
            "arm-none-eabi-gcc": [harness.ARM_CC, "--version"],
            "qemu-system-arm": [harness.QEMU, "--version"],
            "host cc": [harness.HOST_CC, "--version"],
        }
    )


def measure(
    ctrl,
    out=None,
    count: int = 1000,
    seed: int = 1,
    source: str = "given",
    name: str = "crazyflie",
    tol64: float = 1e-5,
    max_fallbacks: int = 0,
    max_ties: int = None,
) -> dict:
    """Run the bench on ``ctrl`` (the two axes, decoupled); the numbers as a dict. With ``out``
    also write ``out/embedded.md`` and ``out/embedded.json`` (this controller alone). ``tol64``
    and ``max_fallbacks``: `icjax._qemu.compare`'s (the C against the float64 law; the vectors
    where the C alone took a capped solve's fallback)."""
    missing = harness.missing_tools()
    if missing:
        raise SystemExit(
            f"embedded_crazyflie: {', '.join(missing)} not on PATH (Debian: apt-get install "
            "gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)"
        )
    axes = harness.crazyflie_axes()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        run = harness.run_embedded(ctrl, Path(tmp) / "compensated", name=name, count=count, seed=seed, kinematic=axes)
        plain = harness.run_embedded(
            ctrl, Path(tmp) / "plain", name=name, count=count, seed=seed, kinematic=axes, transform=harness.plain_feedforward
        )
        header = (Path(tmp) / "compensated" / "src" / f"{name}.h").read_text()
    report = harness.compare(
        run,
        ctrl,
        tol=1e-5,
        tol64=tol64,
        max_ties=count // 100 if max_ties is None else max_ties,
        max_fallbacks=max_fallbacks,
    )
    assert plain.arm_lines == plain.host_lines, "the plain variant: ARM and host differ"
    assert np.array_equal(plain.x, run.x) and np.array_equal(plain.preview, run.preview)
    u64, _ = harness.jax_law(ctrl, run.x.astype(float), run.preview.astype(float), np.float64)
    u32, _ = harness.jax_law(ctrl, run.x, run.preview, np.float32)
    bound = harness._bounds(ctrl)
    budget = icjax.embedded.operation_budget(ctrl, CLOCK_HZ, PERIOD_S, instructions=run.instructions["max"])
    seconds = time.perf_counter() - t0
    parts = [
        dict(
            kind=f"{type(p).__name__}{' (safe)' if p.safe else ''}{' (robust)' if getattr(p, 'robust', False) else ''}",
            n=int(np.shape(p.B)[0]),
            m=int(np.shape(p.B)[1]),
            N=int(p.horizon),
            facets=[d["facets"] for d in (q.describe() for q in p.pairs) if "facets" in d],  # the closed form's
            filter_rows=int(np.shape(p.safety.G)[0]) if p.safety is not None else 0,
        )
        for p in ctrl.parts
    ]
    fp = run.controller
    ties = report["ties"]
    return {
        "controller": source,
        "parts": parts,
        "vectors": int(count),
        "seed": int(seed),
        "seconds": seconds,
        "controller_object": {
            "flash": fp.flash,
            "ram": fp.ram,
            "text": fp.text,
            "rodata": fp.rodata,
            "data": fp.data,
            "bss": fp.bss,
            "stack_bound": fp.stack,
            "frames": fp.frames,
            "data_bytes": run.data_bytes,
            "command": " ".join([Path(fp.command[0]).name, *fp.command[1:-4], "-c", f"{name}.c", "-o", f"{name}.o"]),
        },
        "test_elf": {
            "flash": run.elf.flash,
            "ram": run.elf.ram,
            "text": run.elf.text,
            "rodata": run.elf.rodata,
            "data": run.elf.data,
            "bss": run.elf.bss,
        },
        "stack_measured": run.stack_bytes,
        "instructions": run.instructions,
        "instructions_plain_sum": plain.instructions,
        "operations": run.operations,
        "header_cost_line": next((line.strip(" *") for line in header.splitlines() if "Worst-case cost" in line), ""),
        "budget": {
            "clock_hz": CLOCK_HZ,
            "period_s": PERIOD_S,
            "cycles_per_op": budget.cycles_per_op,
            "load_cycles": budget.load_cycles,
            "wait_states": budget.wait_states,
            "cycles": budget.cycles,
            "arithmetic_cycles": budget.arithmetic,
            "memory_cycles": budget.memory,
            "seconds": budget.seconds,
            "fraction": budget.fraction,
            "lower_s": budget.lower_s,
            "upper_s": budget.upper_s,
        },
        "accuracy": {
            "arm_equals_host": True,
            "status_mismatch_jax32": len(report["status_mismatch"]),
            "fallbacks": report["fallbacks"],
            "tol64": tol64,
            "c_vs_jax32": report["max_rel_error"],
            "jax32_vs_jax64": report["jax32_rel_error_64"],
            "jax32_excused": len(report["jax32_excused"]),
            "ties": ties,
            "tie_errors": {
                str(i): {
                    "c": float((np.abs(run.u[i] - u64[i]) / bound).max()),
                    "jax32": float((np.abs(u32[i] - u64[i]) / bound).max()),
                }
                for i in ties
            },
            "compensated_vs_jax64": _errors(run, u64, bound, ties + report["fallbacks"]),
            "plain_vs_jax64": _errors(plain, u64, bound, ties + report["fallbacks"]),
        },
        "status_bits": {str(1 << b): int(np.sum(run.status & (1 << b) > 0)) for b in range(6)},
        "fixed_cost": all(type(pair).C_FIXED_COST for p in ctrl.parts for pair in p.pairs),
    }


def _errors(run, u64, bound, ties=()) -> dict:
    """C float against the float64 law: over all vectors, without the float32 ties, and where
    no bit is set (neither the clip nor the filter acts, the LP is feasible)."""
    e = (np.abs(run.u.astype(float) - u64) / bound).max(axis=1)
    free, untied = run.status == 0, np.ones(len(e), bool)
    untied[list(ties)] = False
    return {
        "max": float(e.max()),
        "max_untied": float(e[untied].max()),
        "rms_untied": float(np.sqrt(np.mean(e[untied] ** 2))),
        "max_status0_untied": float(e[free & untied].max()),
        "status0_vectors": int(free.sum()),
    }


def _section(d: dict) -> str:
    c, e, a, b = d["controller_object"], d["test_elf"], d["accuracy"], d["budget"]
    ops, ins, ins0 = d["operations"], d["instructions"], d["instructions_plain_sum"]
    k, p = a["compensated_vs_jax64"], a["plain_vs_jax64"]
    parts = "; ".join(
        f"{q['kind']} n={q['n']} m={q['m']} N={q['N']}, {'/'.join(map(str, q['facets'])) or 'no'} facets, "
        f"{q['filter_rows']} filter rows"
        for q in d["parts"]
    )
    cyc = b["cycles_per_op"]
    nx = sum(q["n"] for q in d["parts"])
    ties = ", ".join(f"vector {i}: C {v['c']:.2e}, float32 JAX {v['jax32']:.2e}" for i, v in a["tie_errors"].items()) or "none"
    fallbacks = (
        f"; {len(a['fallbacks'])} of them where the C alone took the facet walk's fallback, the outer law, flagged "
        f"MAX_PIVOTS: float32 rounding ended its walk on a near-parallel neighbour without a certificate (vectors "
        f"{', '.join(map(str, a['fallbacks']))})"
        if a.get("fallbacks")
        else ""
    )
    return f"""## {d["controller"]}

{parts}. One `icjax.decoupled` step over x ({nx}), preview (801 x {nx}), u (2), `precision="float"`,
compiled with `{c["command"]}`. {d["seconds"]:.0f} s.

### Footprint (`arm-none-eabi-size -A`, `icjax.embedded.footprint`)

| | flash (text + rodata + data) | text | rodata | RAM (data + bss) |
|---|---:|---:|---:|---:|
| controller object | {c["flash"]} B | {c["text"]} | {c["rodata"]} | {c["ram"]} B |
| test ELF (+ startup, generator, newlib printf, semihosting) | {e["flash"]} B | {e["text"]} | {e["rodata"]} | {e["ram"]} B (data {e["data"]}, bss {e["bss"]}) |

The export's data: {c["data_bytes"]} B of `static const` arrays (arrays equal across parts are written once, e.g. the
two axes' feedforward tables where their laws coincide). No mutable state (RAM 0). Stack of one
step: **{d["stack_measured"]} B measured** on the device (painted and scanned around each call);
GCC's static bound {c["stack_bound"]} B (`-fstack-usage -fcallgraph-info`, the deepest call path;
frames {c["frames"]}): {100 * d["stack_measured"] / TASK_STACK:.0f} % of the stabilizer task's {TASK_STACK} B.

### Time per step

Worst-case operations from the exported header: **{sum(ops.values())}** ({ops["mul"]} multiplications,
{ops["add"]} additions/subtractions, {ops["div"]} divisions, {ops["cmp"]} comparisons; no square roots;
{"fixed trip counts" if d.get("fixed_cost", True) else "bounded loops: a bound, the facet walk's cost varies with the state"}).

- Estimate (cycle model, `icjax.embedded.operation_budget`: {cyc["mul"]} cycle per multiply and add,
  {cyc["div"]} per divide, {cyc["cmp"]} per compare, two {b["load_cycles"]:g}-cycle operand loads per multiply and
  {b["wait_states"]}/4 flash wait cycles per coefficient): {b["arithmetic_cycles"]:.0f} arithmetic + {b["memory_cycles"]:.0f} memory =
  **{b["cycles"]:.0f} cycles = {b["seconds"] * 1e6:.0f} us at 168 MHz, {100 * b["fraction"]:.1f} % of the 10 ms period**.
- QEMU `-icount` (instructions, not cycles): {ins["mean"]:.0f} per step (min {ins["min"]:.0f}, max {ins["max"]:.0f}):
  {b["lower_s"] * 1e6:.0f} us at one instruction per cycle to {b["upper_s"] * 1e6:.0f} us with every instruction
  waiting the full flash latency ({1 + b["wait_states"]} cycles, no ART hits) and 14 cycles per division:
  {100 * b["lower_s"] / b["period_s"]:.1f} to {100 * b["upper_s"] / b["period_s"]:.1f} % of the period.
- The compensated feedforward sum: {ins["max"] - ins0["max"]:.0f} of these instructions (plain sum {ins0["max"]:.0f}).

### Accuracy ({d["vectors"]} vectors generated on the device, seed {d["seed"]})

ARM == host bit for bit (inputs, status bits, the vectors' hashes); status bits equal to the
float32 JAX law's ({a["status_mismatch_jax32"]} mismatches{fallbacks}). max |u_C - u| / (the input's bound):

| C float against the float64 JAX law | all | without ties{" and fallbacks" if a.get("fallbacks") else ""} | status 0, without ties | rms |
|---|---:|---:|---:|---:|
| Kahan-compensated feedforward (now) | {k["max"]:.2e} | {k["max_untied"]:.2e} | {k["max_status0_untied"]:.2e} | {k["rms_untied"]:.2e} |
| plain running sum (before) | {p["max"]:.2e} | {p["max_untied"]:.2e} | {p["max_status0_untied"]:.2e} | {p["rms_untied"]:.2e} |

({k["status0_vectors"]} vectors have status 0: no clip, no filter, LP feasible.) Ties: vectors where
two facets' ratios are equal to float32's rounding and float32 picks the other one, whose
decomposition differs (the law is discontinuous there): {ties}.

Against the float32 JAX law (`icjax.step`, feedforward by its backward recursion): max
{a["c_vs_jax32"]:.2e}; that law is itself up to {a["jax32_vs_jax64"]:.2e} from float64 (with the ties), and at
{a["jax32_excused"]} vectors the C and it differ by more than 1e-5 where the C is within {a.get("tol64", 1e-5):.0e} of float64
(its recursion's rounding, not the C's).

Status bits set (1 saturated, 2 infeasible, 4 filtered, 8 empty): {d["status_bits"]}.
"""


def _summary(runs: list) -> str:
    """One row per controller: flash, RAM, stack, the worst case and its share of the period,
    QEMU's instructions, the accuracy and the fallbacks (the sections below give the details)."""
    header = [
        "controller",
        "flash [B]",
        "RAM + stack [B]",
        "worst-case operations",
        "cycle model: share of 10 ms",
        "QEMU instructions mean / max",
        "C vs float64 law (untied)",
        "C-only fallbacks",
    ]
    rows = []
    for d in runs:
        c, b, ins, a = d["controller_object"], d["budget"], d["instructions"], d["accuracy"]
        rows.append(
            [
                d["controller"].split(" (")[0].replace("icjax.quadrotor.", ""),
                str(c["flash"]),
                str(c["ram"] + d["stack_measured"]),
                str(sum(d["operations"].values())),
                f"{100 * b['fraction']:.1f} %",
                f"{ins['mean']:.0f} / {ins['max']:.0f}",
                f"{a['compensated_vs_jax64']['max_untied']:.1e}",
                f"{len(a.get('fallbacks', []))} of {d['vectors']}",
            ]
        )
    return "## Summary\n\n" + "\n".join(markdown_table(header, rows)) + "\n\n"


def write(runs: list, out, meta: dict):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "embedded.json").write_text(json.dumps({"meta": meta, "sources": SOURCES, "runs": runs}, indent=2, default=float))
    m = meta
    text = (
        f"""# The Crazyflie's two-axis controller on the STM32F405 (Cortex-M4F, 168 MHz)

`{m["command"]}` on {m["date"]} ({m["platform"]}, {m["cpus"]} CPUs; {m["arm-none-eabi-gcc"]}; {m["qemu-system-arm"]};
host {m["host cc"]}; JAX {m["jax"]}).

The bench (icjax/_qemu: startup code, linker script, on-device generator) runs each
controller's exported step under `qemu-system-arm -machine netduinoplus2` (semihosting) on 1000
(x, preview) vectors generated on the device: per axis, smooth references (minimum-jerk
segments through random waypoints with holds, sines) within the workspace less 0.25 m, 4 m/s
and 3 m/s^2, hover, and a sixth of them the experiment's step; states near them (2, 10, 30 %
tracking errors) or anywhere in and around each axis's domain; a quarter of the references end
inside the window. The same C built for the host gives the same bits; the JAX law in float32
and float64 on the same vectors gives the accuracy.

Context (where each number comes from):

- Stack: the firmware's stabilizer task, which runs the controllers, has {TASK_STACK} B in all
  ({SOURCES["stabilizer stack"]}).
- Period: {SOURCES["position rate"]} (10 ms).
- Flash: {SOURCES["flash wait states"]} (5 wait states at 168 MHz, prefetch and ART caches on).
- FPU: {SOURCES["FPU cycles"]}; no fused multiply-add is generated under `-std=c99`
  (`-ffp-contract=off`). The cycle counts are an estimate, the QEMU instruction count a
  cross-check (QEMU models neither the pipeline nor the wait states; its DWT cycle counter
  reads 0).
- Before this change (commit 2deaf41's export_c) the closed form kept two per-facet arrays and
  the filter a per-row array on the stack: 760 B measured for the stand-in design, 1048 B for
  the experiment's robust IC (302 and 208 facets, 230 and 139 filter rows); both now pass over
  facets and rows twice instead.

"""
        + _summary(runs)
        + "\n".join(_section(d) for d in runs)
    )
    (out / "embedded.md").write_text(text)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/crazyflie")
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--rate",
        action="store_true",
        help="the rate model's robust safe LQR, IC and eIC (IC by the facet walk) instead; --out results/crazyflie/rate",
    )
    args = ap.parse_args()
    from icjax import quadrotor as q

    if args.rate:
        return rate(args)
    controllers = [
        harness.crazyflie_controller(N=800, stand_in=True),
        # the double integrator's robust safe IC of the study committed first (results/crazyflie/crazyflie.md)
        (
            q.designs(800, kinds=("ic",), model="double_integrator")["ic"].controller,
            "icjax.quadrotor.designs(N=800, model='double_integrator')['ic'] (the first study's robust safe IC)",
        ),
        harness.crazyflie_controller(N=800),  # the rate model's robust safe saturated LQR: the one to fly
    ]
    runs = [measure(ctrl, count=args.count, seed=args.seed, source=source) for ctrl, source in controllers]
    meta = {**machine(), "command": " ".join(["python", "experiments/embedded_crazyflie.py", *sys.argv[1:]])}
    write(runs, args.out, meta)
    print((Path(args.out) / "embedded.md").read_text())
    return runs


#: the C against the float64 law for the facet walk: its cells' weights are solved online in
#: float32 (no per-cell reals stored), measured up to 2.8e-5 of the bound (the float32 JAX law,
#: with weights from float64 pseudo-inverses, 7e-6)
WALK_TOL64 = 5e-5


def rate(args):
    """The rate model's two-axis robust safe controllers at N = 800: the saturated LQR, IC and
    eIC, IC and eIC by the facet walk (`icjax.pairs.facet_walk`, the C of icjax/_c/facet_walk.c)."""
    from icjax import quadrotor as q

    d = q.designs(800, kinds=("lqr", "ic", "eic"), solver="facet_walk")
    lqr = "icjax.quadrotor.designs(N=800)['lqr'] (the rate model's robust safe saturated LQR)"
    runs = [measure(d["lqr"].controller, count=args.count, seed=args.seed, source=lqr)]
    for kind, title in (("ic", "IC"), ("eic", "eIC")):
        source = f"icjax.quadrotor.designs(N=800, solver='facet_walk')['{kind}'] (the rate model's robust safe {title}, the facet walk)"
        runs.append(
            measure(
                d[kind].controller,
                count=args.count,
                seed=args.seed,
                source=source,
                tol64=WALK_TOL64,
                max_fallbacks=args.count // 100,
                max_ties=args.count // 50,  # near-parallel facets: more float32 ties than the closed form's
            )
        )
    meta = {**machine(), "command": " ".join(["python", "experiments/embedded_crazyflie.py", *sys.argv[1:]])}
    write(runs, args.out, meta)
    print((Path(args.out) / "embedded.md").read_text())
    return runs


if __name__ == "__main__":
    main()
