"""Tests run with float64 available (jax_enable_x64); float32 runs cast explicitly."""

import jax

jax.config.update("jax_enable_x64", True)
