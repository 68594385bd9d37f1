"""sweep over 4 host devices equals plain vmap (run in a subprocess: XLA_FLAGS must be set first)."""

import os
import subprocess
import sys
import textwrap

import pytest


@pytest.mark.slow
def test_sweep_on_four_cpu_devices_equals_vmap():
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np, icjax
        assert len(jax.devices()) == 4, jax.devices()
        p = icjax.paper_problem()
        ic = icjax.design_ic(p)
        rng = np.random.default_rng(0)
        refs, _ = icjax.references.random_references(rng, 10, N=40, domain=ic.omega_low)
        x0 = rng.uniform(-1, 1, (10, 2))
        out = icjax.sweep(ic, x0, refs)   # 10 is not a multiple of 4: padded and cut
        ref = jax.vmap(lambda a, b: icjax.simulate(ic, a, b))(x0, refs)
        assert out.x.shape == (10, 41, 2)
        np.testing.assert_allclose(np.asarray(out.x), np.asarray(ref.x), atol=1e-12)
        np.testing.assert_array_equal(np.asarray(out.infeasible), np.asarray(ref.infeasible))
        even = icjax.sweep(ic, x0[:8], refs[:8])   # no padding: the result stays sharded
        assert len(even.x.sharding.device_set) == 4
        np.testing.assert_allclose(np.asarray(even.x), np.asarray(ref.x[:8]), atol=1e-12)
        print("SWEEP-OK")
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "SWEEP-OK" in res.stdout
