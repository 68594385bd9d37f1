"""The Crazyflie's two-axis controller on its own processor: flash, RAM, stack, instructions and
the operation budget per step on the STM32F405 (Cortex-M4F, 168 MHz) under QEMU, and its
accuracy against the JAX law.

    python experiments/embedded_crazyflie.py --out results/crazyflie [--count 1000]

The controller is the experiment's (`icjax.quadrotor.designs`, its decoupled combination) where
it exists, else the stand-in of tests/embedded/harness.py (`crazyflie_controller`: safe IC per
axis at N = 800, low-gain weights (Q, 10 R)). It is exported in float (`icjax.export_c`),
cross-compiled with ``arm-none-eabi-gcc -std=c99 -O2 -mcpu=cortex-m4 -mthumb
-mfpu=fpv4-sp-d16 -mfloat-abi=hard -Wall -Wextra -Werror -pedantic`` and run by the embedded
bench of the tests (tests/embedded: startup code, linker script, the on-device generator of the
(x, preview) vectors) under ``qemu-system-arm -machine netduinoplus2``, against the same C
built for the host and the JAX law (float32 and float64) on the same vectors. The same bench
runs the export with the plain running feedforward sum (before the compensated one) for the
accuracy comparison. Writes ``embedded.md`` and ``embedded.json`` (only those two files).

The crazyflie experiment can call `measure(controller, out)` with its own controller.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import icjax  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from embedded import harness  # noqa: E402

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


def _version(cmd) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True).stdout.splitlines()[0].strip()
    except (OSError, IndexError):
        return "unavailable"


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "arm-none-eabi-gcc": _version([harness.ARM_CC, "--version"]),
        "qemu-system-arm": _version([harness.QEMU, "--version"]),
        "host cc": _version([harness.HOST_CC, "--version"]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _errors(run, u64, bound) -> dict:
    """C float against the float64 law: over all vectors and where no bit is set (neither
    the clip nor the filter acts, the LP is feasible)."""
    e = (np.abs(run.u.astype(float) - u64) / bound).max(axis=1)
    free = run.status == 0
    return {"max": float(e.max()), "rms": float(np.sqrt(np.mean(e**2))), "max_status0": float(e[free].max()),
            "status0_vectors": int(free.sum())}


def measure(ctrl, out, count: int = 1000, seed: int = 1, source: str = "given", name: str = "crazyflie") -> dict:
    """Run the bench on ``ctrl`` (the two axes, decoupled), write ``out/embedded.md`` and
    ``out/embedded.json``; return the numbers."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    missing = harness.missing_tools()
    if missing:
        raise SystemExit(f"embedded_crazyflie: {', '.join(missing)} not on PATH (Debian: apt-get install "
                         "gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
    axes = harness.crazyflie_axes()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        run = harness.run_embedded(ctrl, Path(tmp) / "compensated", name=name, count=count, seed=seed, kinematic=axes)
        plain = harness.run_embedded(ctrl, Path(tmp) / "plain", name=name, count=count, seed=seed, kinematic=axes,
                                     transform=harness.plain_feedforward)
        header = (Path(tmp) / "compensated" / "src" / f"{name}.h").read_text()
    report = harness.compare(run, ctrl, tol=1e-5, tol64=1e-5)
    assert plain.arm_lines == plain.host_lines, "the plain variant: ARM and host differ"
    assert np.array_equal(plain.x, run.x) and np.array_equal(plain.preview, run.preview)
    u64, _ = harness.jax_law(ctrl, run.x.astype(float), run.preview.astype(float), np.float64, window=False)
    bound = harness._bounds(ctrl)
    budget = icjax.embedded.operation_budget(ctrl, CLOCK_HZ, PERIOD_S, instructions=run.instructions["max"])
    seconds = time.perf_counter() - t0
    parts = [dict(kind=f"{type(p).__name__}{' (safe)' if p.safe else ''}", n=int(np.shape(p.B)[0]), m=int(np.shape(p.B)[1]),
                  N=int(p.horizon)) for p in ctrl.parts]
    fp = run.controller
    data = {
        "meta": {**machine(), "command": " ".join(["python", *sys.argv]) if sys.argv and sys.argv[0].endswith("embedded_crazyflie.py")
                 else "embedded_crazyflie.measure", "controller": source, "parts": parts, "vectors": int(count),
                 "seed": int(seed), "seconds": seconds},
        "controller_object": {"flash": fp.flash, "ram": fp.ram, "text": fp.text, "rodata": fp.rodata, "data": fp.data,
                              "bss": fp.bss, "stack_bound": fp.stack, "frames": fp.frames, "data_bytes": run.data_bytes,
                              "command": " ".join([Path(fp.command[0]).name, *fp.command[1:-4], "-c", f"{name}.c", "-o", f"{name}.o"])},
        "test_elf": {"flash": run.elf.flash, "ram": run.elf.ram, "text": run.elf.text, "rodata": run.elf.rodata,
                     "data": run.elf.data, "bss": run.elf.bss},
        "stack_measured": run.stack_bytes,
        "stabilizer_task_stack": TASK_STACK,
        "instructions": run.instructions,
        "instructions_plain_sum": plain.instructions,
        "operations": run.operations,
        "budget": {"clock_hz": CLOCK_HZ, "period_s": PERIOD_S, "cycles_per_op": budget.cycles_per_op,
                   "load_cycles": budget.load_cycles, "wait_states": budget.wait_states, "cycles": budget.cycles,
                   "arithmetic_cycles": budget.arithmetic, "memory_cycles": budget.memory, "seconds": budget.seconds,
                   "fraction": budget.fraction, "lower_s": budget.lower_s, "upper_s": budget.upper_s},
        "accuracy": {
            "arm_equals_host": True,
            "status_mismatch_jax32": len(report["status_mismatch"]),
            "c_vs_jax32_window": report["max_rel_error"],
            "c_vs_jax32_recursion": report["max_rel_error_jax32_recursion"],
            "jax32_window_vs_jax64": report["jax32_rel_error_64"],
            "jax32_recursion_vs_jax64": report["jax32_recursion_rel_error_64"],
            "compensated_vs_jax64": _errors(run, u64, bound),
            "plain_vs_jax64": _errors(plain, u64, bound),
        },
        "status_bits": {str(1 << b): int(np.sum(run.status & (1 << b) > 0)) for b in range(6)},
        "header_cost_line": next((line.strip(" *") for line in header.splitlines() if "Worst-case cost" in line), ""),
        "sources": SOURCES,
    }
    (out / "embedded.json").write_text(json.dumps(data, indent=2, default=float))
    (out / "embedded.md").write_text(_markdown(data))
    return data


def _markdown(d: dict) -> str:
    m, c, e, a, b = d["meta"], d["controller_object"], d["test_elf"], d["accuracy"], d["budget"]
    ops, ins, ins0 = d["operations"], d["instructions"], d["instructions_plain_sum"]
    k, p = a["compensated_vs_jax64"], a["plain_vs_jax64"]
    parts = "; ".join(f"{q['kind']} n={q['n']} m={q['m']} N={q['N']}" for q in m["parts"])
    cyc = b["cycles_per_op"]
    return f"""# The Crazyflie's two-axis controller on the STM32F405 (Cortex-M4F, 168 MHz)

`{m['command']}` on {m['date']} ({m['platform']}, {m['cpus']} CPUs; {m['arm-none-eabi-gcc']}; {m['qemu-system-arm']};
host {m['host cc']}; JAX {m['jax']}). {m['seconds']:.0f} s.

Controller: {m['controller']} ({parts}), one `icjax.decoupled` step over x (4), preview (801 x 4),
u (2), exported with `precision="float"` and compiled with `{c['command']}`.

## Footprint (`arm-none-eabi-size -A`, `icjax.embedded.footprint`)

| | flash (text + rodata + data) | text | rodata | RAM (data + bss) |
|---|---:|---:|---:|---:|
| controller object | {c['flash']} B | {c['text']} | {c['rodata']} | {c['ram']} B |
| test ELF (+ startup, generator, newlib printf, semihosting) | {e['flash']} B | {e['text']} | {e['rodata']} | {e['ram']} B (data {e['data']}, bss {e['bss']}) |

The export's data are {c['data_bytes']} B of `static const` arrays; GCC merges identical ones (here the
two axes' feedforward tables where their laws coincide), hence the smaller rodata. The controller
has no mutable state (RAM 0: all data `static const` in flash). Its stack per step:
**{d['stack_measured']} B measured** on the device (painted and scanned around each call), equal to GCC's
static bound ({c['stack_bound']} B, `-fstack-usage -fcallgraph-info`: the deepest call path, frames
{c['frames']}). The Crazyflie firmware's stabilizer task, which runs the controllers, has
{d['stabilizer_task_stack']} B of stack in all ({d['sources']['stabilizer stack']}); the step takes
{100 * d['stack_measured'] / d['stabilizer_task_stack']:.0f} % of it. (Before this change, at commit
2deaf41, the closed form kept two per-facet arrays on the stack: 760 B measured for the same
controller; now it passes over the facets twice.)

## Time per step

Worst-case operations per step, from the exported header: **{sum(ops.values())}** ({ops['mul']} multiplications,
{ops['add']} additions/subtractions, {ops['div']} divisions, {ops['cmp']} comparisons; no square
roots; fixed trip counts). `{d['header_cost_line']}`

Estimate at 168 MHz against the 10 ms position loop ({d['sources']['position rate']}), an estimate
by a cycle model, not a measurement (`icjax.embedded.operation_budget`): FPU cycles per operation
as the Cortex-M4 TRM lists them (multiply and add {cyc['mul']}, divide {cyc['div']}, compare
{cyc['cmp']} = VCMP + VMRS; no fused multiply-add under `-std=c99`), two operand loads per
multiplication ({b['load_cycles']:g} cycles each, VLDR) and the flash wait states of the coefficient
streamed through 16-byte flash lines ({b['wait_states']} wait states at 168 MHz: {d['sources']['flash wait states']}),
integer work left out:

- {b['arithmetic_cycles']:.0f} arithmetic + {b['memory_cycles']:.0f} memory cycles = **{b['cycles']:.0f} cycles = {b['seconds'] * 1e6:.0f} us,
  {100 * b['fraction']:.1f} % of the 10 ms period**.
- Cross-check, QEMU `-icount` (instructions, not cycles): {ins['mean']:.0f} instructions per step
  (min {ins['min']:.0f}, max {ins['max']:.0f}): {b['lower_s'] * 1e6:.0f} us at one instruction per cycle (the M4's best),
  {b['upper_s'] * 1e6:.0f} us if every instruction waited the full flash latency ({1 + b['wait_states']} cycles) and each
  division its 14 cycles (no ART cache hits at all): {100 * b['lower_s'] / b['period_s']:.1f} to {100 * b['upper_s'] / b['period_s']:.1f} % of the period.
- The compensated feedforward sum costs {ins['max'] - ins0['max']:.0f} instructions per step of these (the
  plain sum: {ins0['max']:.0f}).

## Accuracy ({m['vectors']} vectors generated on the device, seed {m['seed']})

ARM output equals the host build's bit for bit (inputs, status bits, the vectors' hashes); the
status bits equal the float32 JAX law's ({a['status_mismatch_jax32']} mismatches). Errors are
max |u_C - u| / (the input's bound, 5 m/s^2):

| | all vectors | status 0 (no clip, no filter) | rms |
|---|---:|---:|---:|
| C float, Kahan-compensated feedforward, vs float64 JAX | {k['max']:.2e} | {k['max_status0']:.2e} | {k['rms']:.2e} |
| C float, plain running sum (before), vs float64 JAX | {p['max']:.2e} | {p['max_status0']:.2e} | {p['rms']:.2e} |

({k['status0_vectors']} vectors have status 0.) The remaining maximum of the compensated build is at
vectors where the safety filter acts (its bound h/g divides float32 rounding by the small input
column g; the float32 JAX law has the same error there), not in the sum.

Against the float32 JAX law (`icjax.step` on the same vectors): C within {a['c_vs_jax32_window']:.2e}
with the feedforward by the window sum of eq. (12) (the C's sum); the float32 JAX law by its
backward recursion (what `icjax.init` takes when the window reaches the end of the reference) is
itself {a['jax32_recursion_vs_jax64']:.2e} off float64 (the window sum {a['jax32_window_vs_jax64']:.2e}), and the C is
{a['c_vs_jax32_recursion']:.2e} from it.

Status bits set (1 saturated, 2 infeasible, 4 filtered, 8 empty): {d['status_bits']}.
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/crazyflie")
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    ctrl, source = harness.crazyflie_controller(N=800)
    data = measure(ctrl, args.out, count=args.count, seed=args.seed, source=source)
    print((Path(args.out) / "embedded.md").read_text())
    return data


if __name__ == "__main__":
    main()
