"""Strict test configuration: CPU flags before jax starts, x64 on, rank promotion raises."""

from jaxwbc import runtime

runtime.configure()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
