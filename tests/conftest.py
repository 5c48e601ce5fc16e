"""Tests run in float64 with strict dtype promotion (STYLE.md, habit 8)."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
