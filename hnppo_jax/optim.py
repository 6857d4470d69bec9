"""Optimizers: the reference's Adam (PyTorch 1.2) as an optax transformation, and the lookahead step.

PyTorch 1.2's Adam adds eps to the raw ``sqrt(v)`` and folds both bias corrections into the step size::

    denom     = sqrt(v_t) + eps
    step_size = lr * sqrt(1 - b2^t) / (1 - b1^t)
    update    = -step_size * m_t / denom

``optax.adam`` instead adds eps to the bias-corrected ``sqrt(v_hat)``. With HN-PPO's gradients clipped to a
global norm of 1e-4 over ~4M parameters, per-entry gradients are ~1e-7, far below eps = 1e-5, so where eps
sits changes the step size by a large factor: the reference numbers need the PyTorch form.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Union

import jax
import jax.numpy as jnp
import optax

ScalarOrSchedule = Union[float, Callable[[jax.Array], jax.Array]]


class TorchAdamState(NamedTuple):
    count: jax.Array  # int32 number of steps taken
    mu: Any
    nu: Any


def torch_adam(learning_rate: ScalarOrSchedule, b1: float = 0.9, b2: float = 0.999,
               eps: float = 1e-5) -> optax.GradientTransformation:
    """Adam exactly as PyTorch 1.2 computes it (eps added before bias correction); updates are deltas."""
    if not callable(learning_rate) and learning_rate < 0:
        raise ValueError(f"torch_adam: learning_rate must be >= 0, got {learning_rate}")
    if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
        raise ValueError(f"torch_adam: betas must be in [0, 1), got b1={b1}, b2={b2}")
    if eps < 0:
        raise ValueError(f"torch_adam: eps must be >= 0, got {eps}")

    def init(params):
        zeros = lambda p: jnp.zeros_like(p)
        return TorchAdamState(count=jnp.zeros((), jnp.int32),
                              mu=jax.tree_util.tree_map(zeros, params),
                              nu=jax.tree_util.tree_map(zeros, params))

    def update(updates, state, params=None):
        del params
        count = state.count + 1
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, updates)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1.0 - b2) * g * g, state.nu, updates)
        t = count.astype(jnp.float32)
        lr = learning_rate(state.count) if callable(learning_rate) else learning_rate
        step_size = lr * jnp.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
        new_updates = jax.tree_util.tree_map(
            lambda m, v: (-step_size * m / (jnp.sqrt(v) + eps)).astype(m.dtype), mu, nu)
        return new_updates, TorchAdamState(count=count, mu=mu, nu=nu)

    return optax.GradientTransformation(init, update)


ADAM_FLAVORS = ("torch", "optax")


def make_adam(learning_rate: ScalarOrSchedule, eps: float = 1e-5, flavor: str = "torch",
              b1: float = 0.9, b2: float = 0.999) -> optax.GradientTransformation:
    """``flavor="torch"``: :func:`torch_adam` (the reference); ``"optax"``: ``optax.adam`` (eps after correction)."""
    if flavor == "torch":
        return torch_adam(learning_rate, b1=b1, b2=b2, eps=eps)
    if flavor == "optax":
        return optax.adam(learning_rate, b1=b1, b2=b2, eps=eps)
    raise ValueError(f"unknown Adam flavor {flavor!r}; expected one of {ADAM_FLAVORS}")


def lookahead_step(optimizer: optax.GradientTransformation, grads: Any, opt_state: Any, params: Any) -> Any:
    """The candidate step dTheta the optimizer would take on ``grads``, without advancing its state.

    Pure: the new optimizer state is discarded, so the caller keeps ``opt_state`` and later takes the real
    step (with the regularizer's gradient added) from the same state. The result is detached: the
    regularizer treats dTheta as a constant.
    """
    updates, _ = optimizer.update(grads, opt_state, params)
    return jax.lax.stop_gradient(updates)
