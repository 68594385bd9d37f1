"""Exported controllers on a Cortex-M microcontroller: cross-compile and measure the footprint.

`arm_build` compiles the ``NAME.c`` written by `icjax.export_c` with the GNU Arm toolchain
(``arm-none-eabi-gcc``) under strict ISO C99 flags for a Cortex-M4F (the STM32F405 of the
Crazyflie 2.x by default) and reads its sections with ``arm-none-eabi-size -A`` (the System V
format: ``.rodata`` apart from ``.text``; the Berkeley format counts read-only data as text).
`section_sizes` does the same for any object or linked ELF.

    import icjax  # icjax.embedded is imported with it (~3 ms)

    out = icjax.export_c(ctrl, "build", name="ctrl", precision="float")
    fp = icjax.embedded.arm_build("build", "ctrl")
    fp.flash, fp.ram        # bytes: text + rodata + data, and data + bss (the stack is extra)

`footprint` exports and builds in one call (the stack of one step too: GCC's call graph);
`operation_budget` states the worst-case operation count per step by kind and what it costs
at a clock against a sampling period (a cycle model: an estimate)::

    icjax.embedded.footprint(ctrl)                     # Footprint: flash, ram, stack
    print(icjax.embedded.operation_budget(ctrl))       # 168 MHz, 10 ms: cycles, % of the period

``-std=c99`` (ISO mode) makes GCC keep ``-ffp-contract=off``: no fused multiply-adds, so the
single-precision code computes the same bits as the float build on a host (x86-64 SSE, AArch64).
Debian/Ubuntu: ``apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi`` (and
``qemu-system-arm`` to run it, as ``tests/test_embedded.py`` does).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CORTEX_M4F",
    "STRICT_C99",
    "CORTEX_M4F_CYCLES",
    "Footprint",
    "Budget",
    "arm_build",
    "footprint",
    "operation_budget",
    "section_sizes",
    "stack_bound",
    "find_tool",
]

CORTEX_M4F = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
"""Code generation for the Cortex-M4F with its single-precision FPU (hard-float ABI)."""

STRICT_C99 = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic")
"""The strict flags every exported controller compiles under (host and target alike)."""

_INSTALL = "Debian/Ubuntu: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi"


@dataclass(frozen=True)
class Footprint:
    """Section sizes in bytes of an object or ELF file (``arm-none-eabi-size -A``).

    ``flash = text + rodata + data`` (``.data`` is stored in flash and copied to RAM at reset),
    ``ram = data + bss`` (static memory only: the stack and the heap come on top).
    ``sections`` holds every allocated section by name; ``.ARM.exidx``/``.ARM.extab``, the
    vector table and the init/fini arrays count as rodata.

    From `arm_build` also: ``stack``, the compiler's bound on the stack of one ``NAME_step``
    call in bytes (GCC's ``-fstack-usage -fcallgraph-info=su``: the largest sum of static
    frames along a call path from ``NAME_step``), ``frames`` (each function's frame) and
    ``external_calls`` (callees outside the file, whose frames the bound leaves out: the
    soft-float routines of ``double`` on the Cortex-M4F; none in ``float``). ``stack`` is
    None where the compiler gives no call graph.
    """

    path: Path
    text: int
    rodata: int
    data: int
    bss: int
    sections: dict = field(default_factory=dict)
    command: tuple = ()
    stack: int | None = None
    frames: dict = field(default_factory=dict)
    external_calls: tuple = ()

    @property
    def flash(self) -> int:
        return self.text + self.rodata + self.data

    @property
    def ram(self) -> int:
        return self.data + self.bss

    def __str__(self) -> str:
        stack = "" if self.stack is None else f", stack of the step {self.stack} B (static bound)"
        return (
            f"{Path(self.path).name}: flash {self.flash} B (text {self.text}, rodata {self.rodata}, "
            f"data {self.data}), RAM {self.ram} B (data {self.data}, bss {self.bss}){stack}"
        )


def find_tool(name: str) -> str:
    """The path of a tool on ``PATH``; FileNotFoundError with the install hint when missing."""
    path = shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"{name} not found on PATH ({_INSTALL}; qemu-system-arm to emulate)")
    return path


def _size_tool(cc: str) -> str:
    """``arm-none-eabi-size`` next to ``arm-none-eabi-gcc`` (the same prefix)."""
    base = Path(cc).name
    prefix = base[: -len("gcc")] if base.endswith("gcc") else "arm-none-eabi-"
    return find_tool(prefix + "size")


_NOT_LOADED = (".comment", ".ARM.attributes", ".debug", ".stab", ".note", ".gnu", ".symtab", ".strtab", ".shstrtab")


def section_sizes(path, size_tool: str = "arm-none-eabi-size") -> Footprint:
    """Text, rodata, data and bss of an object or ELF from ``SIZE -A`` (System V format).

    ``.text*`` is text; ``.rodata*``, ``.isr_vector``, ``.ARM.ex*``, ``.init_array``,
    ``.fini_array``, ``.preinit_array`` are rodata; ``.data*`` data; ``.bss*``, ``COMMON``
    bss; debug, comment and attribute sections are not loaded and not counted.
    """
    tool = find_tool(size_tool) if not Path(size_tool).is_absolute() else size_tool
    cmd = (tool, "-A", str(path))
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr}")
    sizes = {}
    for line in res.stdout.splitlines()[2:]:
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = sizes.get(parts[0], 0) + int(parts[1])
    text = rodata = data = bss = 0
    loaded = {}
    for name, size in sizes.items():
        if name.startswith(_NOT_LOADED):
            continue
        loaded[name] = size
        if name.startswith(".text"):
            text += size
        elif name.startswith((".data", ".sdata")):
            data += size
        elif name.startswith((".bss", ".sbss", "COMMON", ".noinit")):
            bss += size
        else:  # .rodata*, .isr_vector, .ARM.exidx/extab, init/fini arrays
            rodata += size
    return Footprint(Path(path), text, rodata, data, bss, loaded, cmd)


def arm_build(
    source_dir,
    name: str = "icjax_ctrl",
    *,
    outdir=None,
    cc: str = "arm-none-eabi-gcc",
    cpu_flags=CORTEX_M4F,
    flags=STRICT_C99,
    extra_flags=(),
) -> Footprint:
    """Cross-compile ``source_dir/NAME.c`` (from `icjax.export_c`) to ``NAME.o`` and measure it.

    Parameters
    ----------
    source_dir : str or Path
        Where ``NAME.h`` and ``NAME.c`` are.
    name : str
        The ``name`` given to `export_c`.
    outdir : str or Path, optional
        Where the object goes (default: ``source_dir``).
    cc : str
        The cross compiler; ``arm-none-eabi-size`` is looked up with the same prefix.
    cpu_flags, flags, extra_flags : sequences of str
        Target (default the Cortex-M4F with its FPU), the strict ISO C99 flags, anything else.

    Returns
    -------
    Footprint
        Of the controller alone (its code, its ``static const`` data), ``command`` the compile
        line. A diagnostic under ``-Werror`` raises RuntimeError with the compiler's output.
    """
    source_dir = Path(source_dir)
    src = source_dir / f"{name}.c"
    if not src.is_file():
        raise FileNotFoundError(f"arm_build: {src} does not exist (run icjax.export_c first)")
    outdir = source_dir if outdir is None else Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    obj = outdir / f"{name}.o"
    compiler = find_tool(cc)
    cmd = (compiler, *flags, *cpu_flags, *extra_flags, "-c", str(src), "-o", str(obj))
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"arm_build: {' '.join(cmd)} failed:\n{res.stderr}")
    fp = section_sizes(obj, _size_tool(compiler))
    # the stack: the same compile with GCC's call graph and frame sizes (no change to the code)
    stack, frames, external = None, {}, ()
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / f"{name}.o"
        cmd_su = (
            compiler,
            *flags,
            *cpu_flags,
            *extra_flags,
            "-fstack-usage",
            "-fcallgraph-info=su",
            "-c",
            str(src),
            "-o",
            str(probe),
        )
        if subprocess.run(cmd_su, capture_output=True, text=True, cwd=tmp).returncode == 0:
            ci = probe.with_suffix(".ci")
            if ci.is_file():
                stack, frames, external = stack_bound(ci.read_text(), f"{name}_step", _aliases(compiler, probe))
    return Footprint(fp.path, fp.text, fp.rodata, fp.data, fp.bss, fp.sections, cmd, stack, frames, external)


def _aliases(compiler: str, obj: Path) -> dict:
    """Functions of an object at the same address (GCC folds identical functions into one,
    e.g. two parts' feedforwards over identical data): ``{name: [names at its address]}``."""
    base = Path(compiler).name
    nm = shutil.which((base[: -len("gcc")] if base.endswith("gcc") else "arm-none-eabi-") + "nm")
    if nm is None:
        return {}
    res = subprocess.run((nm, "-S", "--defined-only", str(obj)), capture_output=True, text=True)
    at = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in "tT":
            at.setdefault((parts[0], parts[1]), []).append(parts[3])
    return {n: names for names in at.values() for n in names}


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')


def stack_bound(callgraph: str, root: str, aliases=None):
    """``(bytes, frames, external)``: the deepest stack of a call of ``root`` from GCC's
    ``-fcallgraph-info=su`` output (the text of a ``.ci`` file): the largest sum of static
    frames along a call path (the exported code has no recursion, no dynamic frames).
    ``frames`` maps each function of the file to its frame; ``external`` lists callees
    outside it (not counted). A callee of the file without a node (a function GCC folded into
    an identical one) takes the frame of a function at its address (``aliases``: name ->
    names at its address, from ``nm``), else the file's largest frame."""
    frames, external, edges = {}, set(), {}
    for title, label in _NODE.findall(callgraph):
        m = re.search(r"(\d+) bytes \((static|dynamic[^)]*)\)", label.replace("\\n", "\n"))
        if m is None:
            external.add(title)
        else:
            if m.group(2) != "static":
                raise ValueError(f"stack_bound: {title} has a {m.group(2)} frame")
            frames[title] = int(m.group(1))
    for src, dst in _EDGE.findall(callgraph):
        edges.setdefault(src, set()).add(dst)
    if root not in frames:
        raise ValueError(f"stack_bound: {root} is not in the call graph")
    largest = max(frames.values())

    def depth(f, path=()):
        if f in path:
            raise ValueError(f"stack_bound: recursion through {f}")
        if f in external:
            return 0
        own = frames.get(f)
        if own is None:  # folded: a twin at the same address
            local = f.split(":")[-1]
            twins = [t for t in (aliases or {}).get(local, ()) if t != local]
            known = [v for k, v in frames.items() if k.split(":")[-1] in twins]
            own = max(known) if known else largest
        return own + max((depth(g, path + (f,)) for g in edges.get(f, ())), default=0)

    called = {g for targets in edges.values() for g in targets}
    return depth(root), {k.split(":")[-1]: v for k, v in frames.items()}, tuple(sorted(external & called))


def footprint(controller, name: str = "icjax_ctrl", precision: str = "float", workdir=None, **build) -> Footprint:
    """Export ``controller`` (`icjax.export_c`) and cross-compile it (`arm_build`): its flash,
    RAM and stack on the Cortex-M4F.

    ``workdir`` keeps the sources and the object (default: a temporary directory, removed);
    ``build`` goes to `arm_build` (``cc``, ``cpu_flags``, ``flags``, ``extra_flags``). Needs
    ``arm-none-eabi-gcc`` (FileNotFoundError with the install hint otherwise)::

        fp = icjax.embedded.footprint(ctrl)
        fp.flash, fp.ram, fp.stack    # bytes: text + rodata + data, data + bss, one step's stack
    """
    from ._export_c import export_c

    find_tool(build.get("cc", "arm-none-eabi-gcc"))
    if workdir is not None:
        export_c(controller, workdir, name=name, precision=precision)
        return arm_build(workdir, name, **build)
    with tempfile.TemporaryDirectory() as tmp:
        export_c(controller, tmp, name=name, precision=precision)
        fp = arm_build(tmp, name, **build)
        return Footprint(
            Path(fp.path.name),
            fp.text,
            fp.rodata,
            fp.data,
            fp.bss,
            fp.sections,
            fp.command,
            fp.stack,
            fp.frames,
            fp.external_calls,
        )


CORTEX_M4F_CYCLES = {"mul": 1, "add": 1, "div": 14, "cmp": 2}
"""Cycles per single-precision operation on the Cortex-M4F's FPU (FPv4-SP), as the Cortex-M4
Technical Reference Manual lists them: VMUL, VADD, VSUB 1; VDIV 14 (VSQRT 14: the exported
code has none); a comparison is VCMP (1) and VMRS (1) to branch on its flags. The fused VFMA
(3 cycles) is not generated: ``-std=c99`` keeps ``-ffp-contract=off``."""

FLASH_WAIT_STATES = 5
"""Flash wait states of the STM32F405 at 168 MHz, as the Crazyflie's firmware sets them
(bitcraze/crazyflie-firmware, ``src/lib/CMSIS/STM32F4xx/Source/system_stm32f4xx.c``:
``FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN | FLASH_ACR_LATENCY_5WS``, prefetch and
the ART accelerator's caches on): each 128-bit flash line the caches miss costs them."""


@dataclass(frozen=True)
class Budget:
    """The worst-case operation count of one step and what it costs at a clock, by the cycle
    model of `operation_budget` (an estimate, not a measurement).

    ``operations``: the counts by kind (`icjax._export_c.operation_counts`); ``arithmetic``:
    their cycles (``sum count * cycles_per_op``); ``memory``: the operands' loads (two per
    multiplication: ``load_cycles`` each, and the flash wait states of the coefficient,
    ``wait_states / 4`` per 4-byte float streamed through 16-byte flash lines); ``cycles``
    the sum; ``seconds`` at ``clock_hz``; ``fraction`` of ``period_s``. ``instructions``
    (optional, e.g. measured under QEMU -icount) gives two bounds: ``lower_s`` (one
    instruction per cycle, the M4's best) and ``upper_s`` (every instruction waiting the full
    flash latency, ``1 + wait_states`` cycles, and each division its 14).
    """

    operations: dict
    cycles_per_op: dict
    load_cycles: float
    wait_states: int
    clock_hz: float
    period_s: float
    instructions: float | None = None

    @property
    def total_operations(self) -> int:
        return int(sum(self.operations.values()))

    @property
    def arithmetic(self) -> float:
        return float(sum(self.operations[k] * self.cycles_per_op[k] for k in self.operations))

    @property
    def memory(self) -> float:
        return float(self.operations["mul"] * (2 * self.load_cycles + self.wait_states / 4))

    @property
    def cycles(self) -> float:
        return self.arithmetic + self.memory

    @property
    def seconds(self) -> float:
        return self.cycles / self.clock_hz

    @property
    def fraction(self) -> float:
        return self.seconds / self.period_s

    @property
    def lower_s(self):
        return None if self.instructions is None else self.instructions / self.clock_hz

    @property
    def upper_s(self):
        if self.instructions is None:
            return None
        extra = self.operations["div"] * (self.cycles_per_op["div"] - 1)
        return (self.instructions * (1 + self.wait_states) + extra) / self.clock_hz

    def __str__(self) -> str:
        ops = ", ".join(f"{v} {k}" for k, v in self.operations.items())
        text = (
            f"{self.total_operations} operations per step ({ops}); estimated {self.cycles:.0f} cycles "
            f"({self.arithmetic:.0f} arithmetic + {self.memory:.0f} loads and flash waits) = "
            f"{self.seconds * 1e6:.0f} us at {self.clock_hz / 1e6:g} MHz, {100 * self.fraction:.2f} % of the "
            f"{self.period_s * 1e3:g} ms period"
        )
        if self.instructions is not None:
            text += (
                f"; from {self.instructions:.0f} instructions: {self.lower_s * 1e6:.0f} us (1 per cycle) to "
                f"{self.upper_s * 1e6:.0f} us ({1 + self.wait_states} cycles each), "
                f"{100 * self.lower_s / self.period_s:.1f} to {100 * self.upper_s / self.period_s:.1f} % of the period"
            )
        return text


def operation_budget(
    controller,
    clock_hz: float = 168e6,
    period_s: float = 0.01,
    *,
    cycles_per_op=None,
    load_cycles: float = 2.0,
    wait_states: int = FLASH_WAIT_STATES,
    instructions=None,
) -> Budget:
    """The worst-case operations of one exported step (``precision="float"`` on the FPU) and
    an estimate of their time against the sampling period.

    The model (state it with the numbers; it is an estimate): each operation its FPU cycles
    (`CORTEX_M4F_CYCLES`: 1 per multiplication and addition, 14 per division, 2 per
    comparison); each multiplication two operand loads (``load_cycles``, VLDR: 2) and its
    coefficient's share of the flash wait states (``wait_states`` per 16-byte line, 5 at
    168 MHz); integer work (indices, loop counters, branches) is left out. Where the step was
    run and its instructions counted (QEMU -icount: `Budget.instructions`), the budget also
    brackets the time between one instruction per cycle and every instruction paying the
    full flash latency. Defaults: the Crazyflie 2.x (STM32F405, 168 MHz) at 100 Hz.

        b = icjax.embedded.operation_budget(ctrl)        # 168 MHz, 10 ms
        b.operations, b.cycles, b.seconds, b.fraction
    """
    from ._export_c import operation_counts

    if not (clock_hz > 0 and period_s > 0):
        raise ValueError(f"clock_hz and period_s must be > 0, got {clock_hz!r}, {period_s!r}")
    cycles = dict(CORTEX_M4F_CYCLES if cycles_per_op is None else cycles_per_op)
    counts = operation_counts(controller)
    missing = set(counts) - set(cycles)
    if missing:
        raise ValueError(f"cycles_per_op lacks {sorted(missing)}")
    return Budget(
        counts,
        cycles,
        float(load_cycles),
        int(wait_states),
        float(clock_hz),
        float(period_s),
        None if instructions is None else float(instructions),
    )
