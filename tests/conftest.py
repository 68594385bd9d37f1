"""Tests run in float64 (the library itself never flips global config).

One persistent JAX compilation cache per test session, shared by the xdist workers and the
subprocesses the tests start (they inherit the environment): most of the suite's time is XLA
compiling, often the same closed loops in several processes (measured on 2 cores, one run each:
the notebook 32 -> 24 s, two Monte Carlo processes 27 -> 19 s, reproduce_paper --quick 30 -> 24 s;
the in-process tests change little). It is made fresh for each session, so nothing carries over
between runs. Set before JAX is imported; a cache dir given in the environment is kept.
"""

import atexit
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the first process of the session (xdist's controller)
    _cache = tempfile.mkdtemp(prefix="icjax-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
