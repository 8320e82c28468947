"""Test setup: two CPU devices, strict rank promotion, a small compilation cache off."""

import os

# Two host devices so that sharded code paths run on a laptop; must be set before jax imports.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
