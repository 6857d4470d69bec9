"""Non-finite guards: a step whose loss or gradient is NaN/Inf is skipped instead of reaching the parameters.

NaN rewards/observations are a common failure in MJX training (and several reference runs crashed with NaN);
skipping the step keeps the parameters usable and a counter makes the event visible in the metrics.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def tree_all_finite(tree: Any) -> jax.Array:
    """Scalar bool: every entry of every leaf is finite (True for an empty tree)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.asarray(True)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def tree_select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise ``where(pred, on_true, on_false)`` for two pytrees of the same structure (pred is scalar)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)
