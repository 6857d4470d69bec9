"""A workaround that lets brax 0.14's PPO run on jax >= 0.10, where `jax.device_put_replicated` is gone.

brax.training.agents.ppo.train still calls `jax.device_put_replicated(tree, devices)`; this installs an
equivalent (a pmap that returns the tree replicated along a new leading device axis) only when jax lacks
it. It changes the `jax` module, so it is opt-in: call `ensure_brax_compat()` before brax's train.
"""

from __future__ import annotations

import jax


def _device_put_replicated(x, devices):
    n = len(devices)
    # axis_name="i": brax's PPO pmaps over axis 'i' (its _PMAP_AXIS_NAME); without it, brax's evaluator fails
    # under the mujoco backend with "mesh should be the same across the entire program".
    return jax.pmap(lambda _: x, axis_name="i", devices=devices)(jax.numpy.arange(n))


def ensure_brax_compat() -> bool:
    """Install the shim if needed; returns whether it was installed."""
    try:
        jax.device_put_replicated  # noqa: B018  (the attribute access raises on jax >= 0.10)
        return False
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated
        return True
