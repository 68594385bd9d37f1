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

``-std=c99`` (ISO mode) makes GCC keep ``-ffp-contract=off``: no fused multiply-adds, so the
single-precision code computes the same bits as the float build on a host (x86-64 SSE, AArch64).
Debian/Ubuntu: ``apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi`` (and
``qemu-system-arm`` to run it, as ``tests/test_embedded.py`` does).
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["CORTEX_M4F", "STRICT_C99", "Footprint", "arm_build", "section_sizes", "find_tool"]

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
    """

    path: Path
    text: int
    rodata: int
    data: int
    bss: int
    sections: dict = field(default_factory=dict)
    command: tuple = ()

    @property
    def flash(self) -> int:
        return self.text + self.rodata + self.data

    @property
    def ram(self) -> int:
        return self.data + self.bss

    def __str__(self) -> str:
        return (f"{Path(self.path).name}: flash {self.flash} B (text {self.text}, rodata {self.rodata}, "
                f"data {self.data}), RAM {self.ram} B (data {self.data}, bss {self.bss})")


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


def arm_build(source_dir, name: str = "icjax_ctrl", *, outdir=None, cc: str = "arm-none-eabi-gcc",
              cpu_flags=CORTEX_M4F, flags=STRICT_C99, extra_flags=()) -> Footprint:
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
    return Footprint(fp.path, fp.text, fp.rodata, fp.data, fp.bss, fp.sections, cmd)
