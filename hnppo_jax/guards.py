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


def select_per_seed(chosen: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per seed (the leading axis of every leaf): ``on_true``'s slice where ``chosen`` [seeds] holds, else
    ``on_false``'s."""
    def pick(a, b):
        return jnp.where(chosen.reshape(chosen.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(pick, on_true, on_false)


def keep_finite_per_seed(new: Any, fallback: Any) -> tuple[Any, jax.Array]:
    """``(healed, ok)``: for every seed (the leading axis of each leaf) whose entries in ``new`` are not all
    finite, that seed's slice of ``fallback`` instead; ``ok`` [seeds] says which seeds were kept.

    The update already refuses a non-finite step, so a non-finite parameter can only come from outside the
    update (a flipped bit, a hand-edited state, a bug in a user's own agent). This is the study's second line:
    it runs on the state between chunks, where one seed's failure must not cost the other seeds anything.
    """
    ok = jax.vmap(tree_all_finite)(new)
    return select_per_seed(ok, new, fallback), ok
