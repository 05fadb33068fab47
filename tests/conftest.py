"""Tests run in float64 where a tolerance must be tight; float32 tests pass
float32 arrays explicitly (they stay float32 with x64 on)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
