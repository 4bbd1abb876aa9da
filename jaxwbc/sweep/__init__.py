"""Vectorised parameter sweeps and gradient tuning."""
