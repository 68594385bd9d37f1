"""Tests run in float64 (the library itself never flips global config), with the XLA flags of
`xla` (set here, before any computation starts a backend)."""

import os

os.environ["XLA_FLAGS"] = __import__("xla").flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
