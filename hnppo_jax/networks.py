"""Target networks (actor and critic) as pure functions of a parameter pytree.

The parameters use PyTorch's layout, ``y = x @ W.T + b`` with ``W`` of shape ``[out, in]``, because the
hypernetwork of the reference generates exactly these tensors and their order/shape fixes the split of its
output vector. The network functions read their depth from the pytree, so the same ``actor_apply`` runs on
parameters produced by a hypernetwork and on plainly initialized ones.

Pytree layout (names are dict keys, order given by :func:`target_shapes`)::

    actor  = {"hidden_0": {"weight", "bias"}, ..., "mean": {"weight", "bias"}, "log_std": [action_dim]}
    critic = {"hidden_0": {"weight", "bias"}, ..., "value": {"weight", "bias"}}
    target = {"actor": actor} or {"actor": actor, "critic": critic}
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

Params = Any  # a (nested) dict of arrays


@dataclasses.dataclass(frozen=True)
class NetworkSpec:
    """Sizes of the target networks; the reference is 15 -> 64 tanh -> 64 tanh -> 6 (actor) / 1 (critic)."""

    obs_dim: int = 15
    action_dim: int = 6
    hidden: tuple[int, ...] = (64, 64)

    def __post_init__(self):
        if not isinstance(self.obs_dim, int) or self.obs_dim < 1:
            raise ValueError(f"NetworkSpec.obs_dim must be a positive int, got {self.obs_dim!r}")
        if not isinstance(self.action_dim, int) or self.action_dim < 1:
            raise ValueError(f"NetworkSpec.action_dim must be a positive int, got {self.action_dim!r}")
        hidden = tuple(self.hidden)
        if not hidden or any((not isinstance(h, int)) or h < 1 for h in hidden):
            raise ValueError(f"NetworkSpec.hidden must be a non-empty tuple of positive ints, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)


# --------------------------------------------------------------------------------------------- shapes


def _mlp_layer_shapes(in_dim: int, hidden: tuple[int, ...], out_dim: int, out_name: str) -> list:
    shapes = []
    sizes = (in_dim,) + hidden
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        shapes.append((f"hidden_{i}", fan_out, fan_in))
    shapes.append((out_name, out_dim, sizes[-1]))
    return shapes


def actor_shapes(spec: NetworkSpec) -> dict[str, tuple[int, ...]]:
    """Ordered ``"path/to/leaf" -> shape`` of the actor (mean MLP, then the log-std vector)."""
    out = {}
    for name, fan_out, fan_in in _mlp_layer_shapes(spec.obs_dim, spec.hidden, spec.action_dim, "mean"):
        out[f"{name}/weight"] = (fan_out, fan_in)
        out[f"{name}/bias"] = (fan_out,)
    out["log_std"] = (spec.action_dim,)
    return out


def critic_shapes(spec: NetworkSpec) -> dict[str, tuple[int, ...]]:
    """Ordered ``"path/to/leaf" -> shape`` of the critic MLP (scalar value output)."""
    out = {}
    for name, fan_out, fan_in in _mlp_layer_shapes(spec.obs_dim, spec.hidden, 1, "value"):
        out[f"{name}/weight"] = (fan_out, fan_in)
        out[f"{name}/bias"] = (fan_out,)
    return out


def target_shapes(spec: NetworkSpec, with_critic: bool) -> dict[str, tuple[int, ...]]:
    """Ordered shapes of the generated pytree: actor (+ log-std), then the critic if ``with_critic``.

    This order is the order in which a hypernetwork's flat output vector is split.
    """
    out = {f"actor/{k}": v for k, v in actor_shapes(spec).items()}
    if with_critic:
        out.update({f"critic/{k}": v for k, v in critic_shapes(spec).items()})
    return out


def target_size(spec: NetworkSpec, with_critic: bool) -> int:
    """Number of generated numbers (5,580 actor-only / 10,829 actor+critic for the reference sizes)."""
    return sum(math.prod(s) for s in target_shapes(spec, with_critic).values())


def _set_path(tree: dict, path: str, value) -> None:
    *parents, leaf = path.split("/")
    node = tree
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value


def _get_path(tree: dict, path: str):
    node = tree
    for p in path.split("/"):
        node = node[p]
    return node


def unflatten_target(flat: jax.Array, spec: NetworkSpec, with_critic: bool) -> Params:
    """Split a flat vector ``[..., target_size]`` into the target pytree (leading batch axes are kept)."""
    shapes = target_shapes(spec, with_critic)
    expected = target_size(spec, with_critic)
    if flat.shape[-1] != expected:
        raise ValueError(f"flat target vector has {flat.shape[-1]} entries, expected {expected}")
    batch = flat.shape[:-1]
    tree: dict = {}
    offset = 0
    for path, shape in shapes.items():
        n = math.prod(shape)
        _set_path(tree, path, flat[..., offset:offset + n].reshape(batch + shape))
        offset += n
    return tree


def flatten_target(params: Params, spec: NetworkSpec, with_critic: bool) -> jax.Array:
    """Inverse of :func:`unflatten_target` (no batch axes)."""
    leaves = [jnp.ravel(_get_path(params, path)) for path in target_shapes(spec, with_critic)]
    return jnp.concatenate(leaves)


# --------------------------------------------------------------------------------------------- apply


def _n_hidden(params: Params) -> int:
    return sum(1 for k in params if k.startswith("hidden_"))


def _linear(layer: Params, x: jax.Array) -> jax.Array:
    return x @ layer["weight"].T + layer["bias"]


def _mlp_trunk(params: Params, x: jax.Array) -> jax.Array:
    for i in range(_n_hidden(params)):
        x = jnp.tanh(_linear(params[f"hidden_{i}"], x))
    return x


def actor_apply(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Gaussian policy head: returns ``(mean, log_std)``, both ``[..., action_dim]``.

    The log-std is a state-independent vector, broadcast to the batch shape of ``obs``.
    """
    mean = _linear(params["mean"], _mlp_trunk(params, obs))
    log_std = jnp.broadcast_to(params["log_std"], mean.shape)
    return mean, log_std


def critic_apply(params: Params, obs: jax.Array) -> jax.Array:
    """State value ``[...]`` (the size-1 output axis is squeezed)."""
    return _linear(params["value"], _mlp_trunk(params, obs))[..., 0]


# --------------------------------------------------------------------------------------------- Gaussian

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Log-density of a diagonal Gaussian, summed over the last (action) axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian, summed over the last (action) axis."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


# --------------------------------------------------------------------------------------------- init


def orthogonal(key: jax.Array, shape: tuple[int, int], gain: float = 1.0) -> jax.Array:
    """A random orthogonal matrix (Haar, as QR with the sign fix) times ``gain``, without LAPACK.

    Why not ``jax.nn.initializers.orthogonal``: its QR is a LAPACK custom call that, batched under
    ``vmap`` (seeds), splits its batch over XLA:CPU's intra-op thread pool and waits on it; two such calls
    running at once on a 2-thread pool each hold a thread and wait for the other forever (seen as a hang of
    the trainer on 2 cores). Modified Gram-Schmidt in plain jnp has no such call and vmaps cleanly.
    """
    rows, cols = shape
    n, k = max(rows, cols), min(rows, cols)
    a = jax.random.normal(key, (n, k), jnp.float32)

    def step(j, q):
        v = a[:, j] - q @ (q.T @ a[:, j])  # q's columns >= j are still zero
        v = v - q @ (q.T @ v)  # re-orthogonalize once for float32 accuracy
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    q = jax.lax.fori_loop(0, k, step, jnp.zeros((n, k), jnp.float32))
    q = q if rows >= cols else q.T
    return gain * q


def _orthogonal_mlp(key: jax.Array, in_dim: int, hidden: tuple[int, ...], out_dim: int, out_name: str,
                    hidden_gain: float, out_gain: float) -> Params:
    layers = _mlp_layer_shapes(in_dim, hidden, out_dim, out_name)
    keys = jax.random.split(key, len(layers))
    params = {}
    for k, (name, fan_out, fan_in) in zip(keys, layers):
        gain = out_gain if name == out_name else hidden_gain
        params[name] = {
            "weight": orthogonal(k, (fan_out, fan_in), gain),
            "bias": jnp.zeros((fan_out,), jnp.float32),
        }
    return params


def init_critic(key: jax.Array, spec: NetworkSpec) -> Params:
    """Plain critic MLP: orthogonal weights with gain sqrt(2) on every layer (output included), zero biases.

    This is the reference's fresh critic (HN-PPO+fc) and the plain-PPO critic (ikostrikov-style init).
    """
    return _orthogonal_mlp(key, spec.obs_dim, spec.hidden, 1, "value", math.sqrt(2.0), math.sqrt(2.0))


def init_actor(key: jax.Array, spec: NetworkSpec) -> Params:
    """Plain actor for the PPO baselines.

    Orthogonal gain sqrt(2) on the hidden layers, gain 0.01 on the mean layer (the common PureJaxRL/CleanRL
    choice: the initial policy is close to zero-mean so early actions are not saturated), zero biases, and
    log-std zeros (unit initial standard deviation).
    """
    params = _orthogonal_mlp(key, spec.obs_dim, spec.hidden, spec.action_dim, "mean", math.sqrt(2.0), 0.01)
    params["log_std"] = jnp.zeros((spec.action_dim,), jnp.float32)
    return params
