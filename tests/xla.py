"""The XLA flags of the test processes (set by conftest.py; subprocesses get them from `flags`).

Compiling the closed loops is most of this suite's time, and XLA's CPU backend compiles about a
third faster with LLVM at -O0 (measured on two monte_carlo / safety tests: 59 s -> 42 s on 2
cores). Its results differ from the default -O3's by rounding only (FMA contraction and the
like), and every assertion of the suite allows more than rounding, except the bit-for-bit
comparisons of one computation done twice, which see the same flags (a subprocess gets them
through `flags`). ``ICJAX_TEST_XLA_OPT=default`` runs the suite as users run the library; CI's
quick loop on the lowest declared versions does.
"""

import os

OPT = [] if os.environ.get("ICJAX_TEST_XLA_OPT") == "default" else ["--xla_backend_optimization_level=0"]


def flags(*extra: str) -> str:
    """``XLA_FLAGS`` for a test process: the caller's, the suite's and ``extra``."""
    have = os.environ.get("XLA_FLAGS", "").split()
    return " ".join(dict.fromkeys(have + OPT + list(extra)))
