"""Vectorised parameter sweeps and gradient tuning.

spec.py     sweep specs (TOML): which Params fields vary, how, over which scenario
run.py      the resumable run in chunks of vmapped rollouts; results, summary, plots
tune.py     gradient tuning of the gains through the closed loop, with optax
command.py  `jaxwbc sweep` and `jaxwbc tune`
"""
