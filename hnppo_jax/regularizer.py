"""The lookahead output regularizer of HN-PPO (reference form; docs/REFERENCE.md section 3, step 5).

    L_reg = beta * (1/T) * sum_{t<T} || Theta_t - h(e_t, theta + dTheta) ||^2

with T the current task id, Theta_t the targets recorded at the start of the task, dTheta the (detached)
step the optimizer is about to take, and the squared L2 norm summed over every generated number. The
paper's equation (sum to T, unsquared norm) is a misprint of this.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from hnppo_jax.hypernet import HypernetSpec, hypernet_apply


def output_regularizer(theta: Any, delta: Any, embeddings: jax.Array, targets: jax.Array, mask: jax.Array,
                       task_id: jax.Array, beta: float | jax.Array, spec: HypernetSpec,
                       entries: jax.Array | None = None) -> jax.Array:
    """Scalar regularizer; differentiate w.r.t. ``theta`` (its gradient is taken at ``theta + delta``).

    Args:
      theta: hypernetwork weights.
      delta: the lookahead step, same structure as ``theta`` (zeros gives the plain output regularizer).
      embeddings: ``[max_tasks, emb]``; only enter through stop_gradient (earlier embeddings are frozen).
      targets: ``[max_tasks, n_outputs]`` recorded at the start of the task (constant).
      mask: ``[max_tasks]`` bool, the recorded slots; intersected with ``arange(max_tasks) < task_id`` so the
        current and later tasks never contribute.
      task_id: T, traced int. The mean is over T tasks; zero when T = 0 (divides by max(T, 1)).
      entries: ``[n_outputs]`` bool, the generated numbers held (None: all); the others are numbers no
        policy reads (HNPPOConfig.task_heads).
    """
    max_tasks = embeddings.shape[0]
    active = jnp.logical_and(mask, jnp.arange(max_tasks) < task_id)
    shifted = jax.tree_util.tree_map(lambda p, d: p + jax.lax.stop_gradient(d), theta, delta)
    frozen_embeddings = jax.lax.stop_gradient(embeddings)
    outputs = jax.vmap(lambda e: hypernet_apply(shifted, e, spec))(frozen_embeddings)
    diff = jax.lax.stop_gradient(targets) - outputs
    if entries is not None:
        diff = jnp.where(entries, diff, 0.0)
    # where (not multiply) so a non-finite value in an unused slot cannot leak in as 0 * inf.
    per_task = jnp.where(active, jnp.sum(diff * diff, axis=-1), 0.0)
    n_tasks = jnp.maximum(jnp.asarray(task_id, jnp.float32), 1.0)
    return beta * jnp.sum(per_task) / n_tasks
