"""The controller: pure JAX, never imports mujoco (it is what gets exported)."""
