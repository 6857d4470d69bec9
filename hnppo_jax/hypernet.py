"""Task-conditioned hypernetwork: embedding -> MLP -> the flat weight vector of the target networks.

Reference architecture: embedding (8) -> Dense 640 ReLU -> Dense 640 ReLU -> one linear head per target
tensor. One linear layer split into pieces is the same function with the same initialization (every head has
fan-in 640), so a single output Dense is used and the result is split by :func:`networks.unflatten_target`.

Every weight and bias starts U(-1/sqrt(fan_in), +1/sqrt(fan_in)), which is PyTorch's ``nn.Linear`` default;
Flax's default (lecun normal, zero bias) would start the generated weights far from the reference's.

Embeddings are not part of ``theta``: they live in a fixed-size array ``[max_tasks, embedding_dim]`` so that
one compiled program serves every task index (the task id is traced data).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from hnppo_jax.networks import NetworkSpec, Params, target_size, unflatten_target


@dataclasses.dataclass(frozen=True)
class HypernetSpec:
    """What the hypernetwork generates (``target``, with or without the critic) and its own sizes."""

    target: NetworkSpec = NetworkSpec()
    generated_critic: bool = True
    embedding_dim: int = 8
    hidden: tuple[int, ...] = (640, 640)

    def __post_init__(self):
        if not isinstance(self.target, NetworkSpec):
            raise ValueError(f"HypernetSpec.target must be a NetworkSpec, got {type(self.target).__name__}")
        if not isinstance(self.embedding_dim, int) or self.embedding_dim < 1:
            raise ValueError(f"HypernetSpec.embedding_dim must be a positive int, got {self.embedding_dim!r}")
        hidden = tuple(self.hidden)
        if any((not isinstance(h, int)) or h < 1 for h in hidden):
            raise ValueError(f"HypernetSpec.hidden must be a tuple of positive ints, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)

    @property
    def n_outputs(self) -> int:
        """Generated numbers per task: 5,580 (actor + log-std) or 10,829 (actor and critic) for 15/6/64-64."""
        return target_size(self.target, self.generated_critic)


def _torch_uniform(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, minval=-bound, maxval=bound)

    return init


class TorchDense(nn.Module):
    """Dense layer with PyTorch's default init for weights AND biases: U(+-1/sqrt(fan_in))."""

    features: int

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return x @ kernel + bias


class HyperNetwork(nn.Module):
    """``embedding [..., emb] -> flat target weights [..., n_outputs]`` (ReLU hidden layers, linear output)."""

    n_outputs: int
    hidden: Sequence[int] = (640, 640)

    @nn.compact
    def __call__(self, embedding):
        x = embedding
        for i, width in enumerate(self.hidden):
            x = nn.relu(TorchDense(width, name=f"hidden_{i}")(x))
        return TorchDense(self.n_outputs, name="head")(x)


def _module(spec: HypernetSpec) -> HyperNetwork:
    return HyperNetwork(n_outputs=spec.n_outputs, hidden=spec.hidden)


def hypernet_init(key: jax.Array, spec: HypernetSpec) -> Params:
    """Hypernetwork weights ``theta`` (embeddings excluded)."""
    dummy = jnp.zeros((spec.embedding_dim,), jnp.float32)
    return _module(spec).init(key, dummy)["params"]


def hypernet_apply(theta: Params, embedding: jax.Array, spec: HypernetSpec) -> jax.Array:
    """Flat generated vector ``[..., n_outputs]`` for one embedding ``[emb]`` or a batch ``[..., emb]``."""
    return _module(spec).apply({"params": theta}, embedding)


def generate_params(theta: Params, embedding: jax.Array, spec: HypernetSpec) -> Params:
    """Target pytree ``{"actor": ..., ["critic": ...]}`` generated for ``embedding`` (vmaps over embeddings)."""
    return unflatten_target(hypernet_apply(theta, embedding, spec), spec.target, spec.generated_critic)


def count_params(tree: Any) -> int:
    return sum(int(math.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def init_embeddings(key: jax.Array, max_tasks: int, embedding_dim: int) -> jax.Array:
    """``[max_tasks, embedding_dim]`` task embeddings drawn N(0, 1), the reference's task-start draw."""
    return jax.random.normal(key, (max_tasks, embedding_dim), jnp.float32)


def record_targets(theta: Params, embeddings: jax.Array, task_id: jax.Array,
                   spec: HypernetSpec) -> tuple[jax.Array, jax.Array]:
    """Regularization targets at the start of task ``task_id``.

    Returns ``targets [max_tasks, n_outputs]`` = h(e_t, theta) for t < task_id (zeros elsewhere) and
    ``mask [max_tasks]`` (bool). Every slot is computed with vmap and then masked, so ``task_id`` may be a
    traced integer and the shapes never depend on it. The targets are detached (fixed for the whole task).
    """
    max_tasks = embeddings.shape[0]
    mask = jnp.arange(max_tasks) < task_id
    outputs = jax.vmap(lambda e: hypernet_apply(theta, e, spec))(embeddings)
    targets = jnp.where(mask[:, None], outputs, 0.0)
    return jax.lax.stop_gradient(targets), mask
