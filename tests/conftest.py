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


#: The suite's heaviest tests (pytest --durations on 2 cores: 30-140 s each), collected first so
#: that xdist's workers start them at once instead of one worker ending on them alone (the
#: schedule hands out tests in collection order). A whole module where its tests share a costly
#: module fixture (test_vehicle), so that the fixture is still built once per worker.
HEAVY_FIRST = (
    "tests/test_experiments.py::test_crazyflie_quick",
    "tests/test_vehicle.py::",
    "tests/test_embedded.py::test_rate_model_ic_by_the_facet_walk_on_stm32f405",
    "tests/test_disturbances.py::test_robust_safe_controllers_never_violate_under_disturbances",
    "tests/test_design.py::test_gradient_safe_ic_and_eic",
    "tests/test_mpc_formulations.py::test_horizon_800_disturbed",
    "tests/test_design.py::test_stack_of_eight_designs_under_vmap_equals_separate_runs",
    "tests/test_notebook.py::",
    "tests/test_experiments.py::test_reproduce_paper_quick",
)


def pytest_collection_modifyitems(config, items):
    """`HEAVY_FIRST` first, in its order; the rest as collected (a stable sort)."""

    def rank(item):
        return next((i for i, key in enumerate(HEAVY_FIRST) if key in item.nodeid), len(HEAVY_FIRST))

    items.sort(key=rank)
