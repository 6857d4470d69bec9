"""Task-conditioned hypernetwork: embedding -> MLP -> the flat weight vector of the target networks.

Reference architecture: embedding (8) -> Dense 640 ReLU -> Dense 640 ReLU -> one linear head per target
tensor. One linear layer split into pieces is the same function with the same initialization (every head has
fan-in 640), so a single output Dense is used and the result is split by :func:`networks.unflatten_target`.

Initializations (``HNET_INITS``, :func:`hypernet_init`'s ``init``):

- ``torch`` (the reference): every weight and bias U(-1/sqrt(fan_in), +1/sqrt(fan_in)), PyTorch's
  ``nn.Linear`` default. The generated weights then have about the same spread (~0.1) whatever the target
  layer's fan-in, and the policy's mean layer is far from PPO's near-zero start (docs/REFERENCE.md, section 7).
- ``bias`` (Beck et al., CoRL 2022, "Bias-HyperInit"): hidden layers as ``torch``, head kernel 0 and head bias
  = the flat PPO init of the target networks (``networks.init_actor`` / ``init_critic``: orthogonal, mean
  layer gain 0.01), so every embedding starts at exactly PPO's own initial actor and critic. A chunked
  hypernetwork takes it only with a base vector (``HypernetSpec.base_vector``): head kernel and bias 0, the
  base vector PPO's init.
- ``hyperfan`` (Chang, Flokas, Lipson, ICLR 2020, hyperfan-in): hidden layers as ``torch``, head bias 0, and
  each head column drawn N(0, s^2 / (d * E[h^2])) so that a generated weight of a target layer has PPO's
  init variance s^2 = gain^2 / max(fan_in, fan_out) (d: the last hidden width, E[h^2]: its second moment over N(0, 1)
  embeddings, measured at init); columns that generate target biases and the log-std start at 0, as PPO's.
- ``ppo-solve`` (a chunked hypernetwork only): ``torch`` at init, then at the first task's start the shared
  head takes its smallest change that makes the first embedding generate PPO's initial networks exactly
  (:func:`solve_chunked_head`; one least-squares solve over the chunks' features, exact while the chunks
  number at most the last hidden width + 1). A chunked head is shared by every chunk, so ``bias`` cannot
  write one tensor's init into it; the solve reaches the same start for one embedding. Why:
  docs/DECISIONS.md, "A compact hypernetwork (chunked)", H7.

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

from hnppo_jax.head_step import solve_head_step
from hnppo_jax.networks import (NetworkSpec, Params, flatten_target, init_actor, init_critic, target_shapes,
                                target_size, unflatten_target)

HNET_INITS = ("torch", "bias", "hyperfan", "ppo-solve")


@dataclasses.dataclass(frozen=True)
class HypernetSpec:
    """What the hypernetwork generates (``target``, with or without the critic) and its own sizes."""

    target: NetworkSpec = NetworkSpec()
    generated_critic: bool = True
    embedding_dim: int = 8
    hidden: tuple[int, ...] = (640, 640)
    # chunk_size > 0: a chunked hypernetwork (von Oswald et al., ICLR 2020): a learned embedding per chunk
    # beside the task embedding, and one small body that emits chunk_size numbers of the target at a time.
    chunk_size: int = 0
    chunk_embedding_dim: int = 8
    # A chunked hypernetwork only: a trainable base vector of n_outputs added to what the chunks emit, one
    # number per generated number (docs/DECISIONS.md, "A compact hypernetwork (chunked)", H9).
    base_vector: bool = False

    def __post_init__(self):
        if not isinstance(self.target, NetworkSpec):
            raise ValueError(f"HypernetSpec.target must be a NetworkSpec, got {type(self.target).__name__}")
        if not isinstance(self.embedding_dim, int) or self.embedding_dim < 1:
            raise ValueError(f"HypernetSpec.embedding_dim must be a positive int, got {self.embedding_dim!r}")
        hidden = tuple(self.hidden)
        if any((not isinstance(h, int)) or h < 1 for h in hidden):
            raise ValueError(f"HypernetSpec.hidden must be a tuple of positive ints, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)
        if not isinstance(self.base_vector, bool):
            raise ValueError(f"HypernetSpec.base_vector must be a bool, got {self.base_vector!r}")
        if self.base_vector and not self.chunk_size:
            raise ValueError("HypernetSpec.base_vector is for a chunked hypernetwork (chunk_size > 0); a dense "
                             "one has a bias per generated number already (its head's)")
        for name in ("chunk_size", "chunk_embedding_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "chunk_size" else 1):
                raise ValueError(f"HypernetSpec.{name} must be an int >= {0 if name == 'chunk_size' else 1}, got {v!r}")

    @property
    def chunked(self) -> bool:
        return self.chunk_size > 0

    @property
    def n_chunks(self) -> int:
        """Chunks that cover the generated vector (the last one's tail is dropped)."""
        return math.ceil(self.n_outputs / self.chunk_size) if self.chunked else 1

    @property
    def n_outputs(self) -> int:
        """Generated numbers per task: 5,580 (actor + log-std) or 10,829 (actor and critic) for 15/6/64-64."""
        return target_size(self.target, self.generated_critic)


CHUNKED_INITS = ("torch", "ppo-solve")  # the inits a chunked hypernetwork takes ('bias' too with a base vector)
DENSE_INITS = ("torch", "bias", "hyperfan")  # the inits a dense one takes


def chunked_inits(spec: HypernetSpec) -> tuple[str, ...]:
    """The inits a chunked ``spec`` takes: :data:`CHUNKED_INITS`, and ``bias`` when it has a base vector (its
    base then holds PPO's init, which the shared head cannot)."""
    return CHUNKED_INITS + (("bias",) if spec.base_vector else ())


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


class ChunkedHyperNetwork(nn.Module):
    """``embedding [..., emb] -> flat target weights [..., n_outputs]``, chunk by chunk: chunk k is
    ``body([embedding, c_k])`` with ``c_k`` a learned chunk embedding (N(0, 1) at init) and ``body`` one
    ReLU MLP with a linear ``chunk_size`` output shared by every chunk, so the hypernetwork can be smaller
    than what it generates (von Oswald et al., ICLR 2020; hypnettorch's ``ChunkedHMLP``)."""

    n_outputs: int
    hidden: Sequence[int]
    chunk_size: int
    n_chunks: int
    chunk_embedding_dim: int
    base_vector: bool = False

    @nn.compact
    def __call__(self, embedding):
        chunks = self.param("chunk_embeddings", nn.initializers.normal(1.0), (self.n_chunks, self.chunk_embedding_dim))
        lead = embedding.shape[:-1]
        e = jnp.broadcast_to(embedding[..., None, :], lead + (self.n_chunks, embedding.shape[-1]))
        x = jnp.concatenate([e, jnp.broadcast_to(chunks, lead + chunks.shape)], axis=-1)
        for i, width in enumerate(self.hidden):
            x = nn.relu(TorchDense(width, name=f"hidden_{i}")(x))
        out = TorchDense(self.chunk_size, name="head")(x)  # [..., n_chunks, chunk_size]
        out = out.reshape(lead + (self.n_chunks * self.chunk_size,))[..., :self.n_outputs]
        if self.base_vector:
            out = out + self.param("base", nn.initializers.zeros, (self.n_outputs,))
        return out


def _module(spec: HypernetSpec) -> nn.Module:
    if spec.chunked:
        return ChunkedHyperNetwork(n_outputs=spec.n_outputs, hidden=spec.hidden, chunk_size=spec.chunk_size,
                                   n_chunks=spec.n_chunks, chunk_embedding_dim=spec.chunk_embedding_dim,
                                   base_vector=spec.base_vector)
    return HyperNetwork(n_outputs=spec.n_outputs, hidden=spec.hidden)


def hypernet_init(key: jax.Array, spec: HypernetSpec, init: str = "torch") -> Params:
    """Hypernetwork weights ``theta`` (embeddings excluded); ``init`` is one of :data:`HNET_INITS`."""
    if init not in HNET_INITS:
        raise ValueError(f"unknown hypernetwork init {init!r}; expected one of {HNET_INITS}")
    if spec.chunked and init not in chunked_inits(spec):
        raise ValueError(f"a chunked hypernetwork takes the torch or ppo-solve init (bias with a base vector), not "
                         f"{init!r}: its output layer is shared by every chunk, so no column can be set to one "
                         "target tensor's init")
    if init == "ppo-solve":
        check_ppo_solve(spec)
    torch_key, target_key = jax.random.split(key)
    dummy = jnp.zeros((spec.embedding_dim,), jnp.float32)
    theta = _module(spec).init(torch_key if init not in CHUNKED_INITS else key, dummy)["params"]
    if init in CHUNKED_INITS:  # ppo-solve's solve happens at the first task's start (hnppo.start_task)
        return theta
    theta = jax.tree_util.tree_map(lambda x: x, dict(theta))  # a plain, mutable copy of the top level
    kernel_shape = theta["head"]["kernel"].shape
    if init == "bias" and spec.chunked:  # the chunks emit 0 and the base vector is PPO's init
        theta["head"] = {"kernel": jnp.zeros(kernel_shape, jnp.float32),
                         "bias": jnp.zeros((kernel_shape[1],), jnp.float32)}
        theta["base"] = ppo_init_flat(target_key, spec)
        return theta
    if init == "bias":
        theta["head"] = {"kernel": jnp.zeros(kernel_shape, jnp.float32),
                         "bias": ppo_init_flat(target_key, spec)}
        return theta
    # hyperfan-in: per generated number, the std that PPO's init gives that target tensor.
    col_std = _ppo_init_std(spec)
    feat_key, kernel_key = jax.random.split(target_key)
    probe = jax.random.normal(feat_key, (256, spec.embedding_dim), jnp.float32)
    h = last_hidden(theta, probe)
    second_moment = jnp.maximum(jnp.mean(h * h), 1e-12)
    scale = col_std / jnp.sqrt(kernel_shape[0] * second_moment)
    theta["head"] = {"kernel": jax.random.normal(kernel_key, kernel_shape, jnp.float32) * scale[None, :],
                     "bias": jnp.zeros((kernel_shape[1],), jnp.float32)}
    return theta


def check_ppo_solve(spec: HypernetSpec) -> None:
    """Raise unless ``spec`` can take the ``ppo-solve`` init: a chunked hypernetwork whose chunks number at most
    its last hidden width + 1, so that one head change fits every chunk exactly."""
    if not spec.chunked:
        raise ValueError("hnet_init='ppo-solve' is for a chunked hypernetwork; a dense one reaches PPO's init "
                         "with 'bias'")
    if spec.n_chunks > spec.hidden[-1] + 1:
        raise ValueError(f"hnet_init='ppo-solve' fits {spec.n_chunks} chunks through a head of "
                         f"{spec.hidden[-1] + 1} features (last hidden width + bias): it needs at most that many "
                         "chunks (a larger chunk_size or a wider last hidden layer)")


def chunk_features(theta: Params, embedding: jax.Array) -> jax.Array:
    """``[n_chunks, hidden[-1]]``: the last hidden activation of a chunked hypernetwork for each chunk of one
    embedding (the features its shared head reads)."""
    chunks = theta["chunk_embeddings"]
    x = jnp.concatenate([jnp.broadcast_to(embedding, (chunks.shape[0], embedding.shape[-1])), chunks], axis=-1)
    return _hidden_layers(theta, x)


def _hidden_layers(theta: Params, x: jax.Array) -> jax.Array:
    """``x`` through theta's ReLU layers ``hidden_0, hidden_1, ...`` (the head excluded)."""
    i = 0
    while f"hidden_{i}" in theta:
        layer = theta[f"hidden_{i}"]
        x = nn.relu(x @ layer["kernel"] + layer["bias"])
        i += 1
    return x


def solve_chunked_head(theta: Params, embedding: jax.Array, target: jax.Array, spec: HypernetSpec,
                       ridge: float = 1e-6) -> Params:
    """``theta`` with the smallest change of its shared head such that ``embedding`` generates ``target``
    (``[n_outputs]``); the padded tail of the last chunk is left where it is. Exact up to ``ridge`` (the
    relative Tikhonov term of :func:`head_step.solve_head_step`) when :func:`check_ppo_solve` passes."""
    features = chunk_features(theta, embedding)
    head = theta["head"]
    outputs = features @ head["kernel"] + head["bias"]  # [n_chunks, chunk_size]
    pad = spec.n_chunks * spec.chunk_size - spec.n_outputs
    wanted = jnp.concatenate([target, outputs.reshape(-1)[spec.n_outputs:]]) if pad else target
    desired = wanted.reshape(outputs.shape) - outputs
    d_kernel, d_bias, _ = solve_head_step(features, jnp.ones((spec.n_chunks,), bool), desired, ridge)
    return {**theta, "head": {"kernel": head["kernel"] + d_kernel, "bias": head["bias"] + d_bias}}


def ppo_init_flat(key: jax.Array, spec: HypernetSpec) -> jax.Array:
    """The flat vector of PPO's own initial actor (+ critic), in the hypernetwork's output order."""
    actor_key, critic_key = jax.random.split(key)
    target = {"actor": init_actor(actor_key, spec.target)}
    if spec.generated_critic:
        target["critic"] = init_critic(critic_key, spec.target)
    return flatten_target(target, spec.target, spec.generated_critic)


def output_layer_mask(spec: HypernetSpec) -> jax.Array:
    """``[n_outputs]`` bool: the generated numbers of the actor's output layer (mean weight and bias, log-std)."""
    pieces = [jnp.full((math.prod(shape),), path.startswith(("actor/mean/", "actor/log_std")), bool)
              for path, shape in target_shapes(spec.target, spec.generated_critic).items()]
    return jnp.concatenate(pieces)


def actor_mean_mask(spec: HypernetSpec) -> jax.Array:
    """``[n_outputs]`` bool: the generated numbers of the actor's mean layer (weight and bias, no log-std)."""
    pieces = [jnp.full((math.prod(shape),), path.startswith("actor/mean/"), bool)
              for path, shape in target_shapes(spec.target, spec.generated_critic).items()]
    return jnp.concatenate(pieces)


def critic_mask(spec: HypernetSpec) -> jax.Array:
    """``[n_outputs]`` bool: the generated critic's numbers (all False without a generated critic)."""
    pieces = [jnp.full((math.prod(shape),), path.startswith("critic/"), bool)
              for path, shape in target_shapes(spec.target, spec.generated_critic).items()]
    return jnp.concatenate(pieces)


def _ppo_init_std(spec: HypernetSpec) -> jax.Array:
    """``[n_outputs]``: std of PPO's init per generated number; 0 for biases and the log-std."""
    pieces = []
    for path, shape in target_shapes(spec.target, spec.generated_critic).items():
        n = math.prod(shape)
        if path.endswith("/weight"):
            gain = 0.01 if path.startswith("actor/mean/") else math.sqrt(2.0)  # init_actor / init_critic
            # an orthogonal [out, in] matrix times gain has entries of variance gain^2 / max(out, in)
            pieces.append(jnp.full((n,), gain / math.sqrt(max(shape)), jnp.float32))
        else:
            pieces.append(jnp.zeros((n,), jnp.float32))
    return jnp.concatenate(pieces)


def last_hidden(theta: Params, embedding: jax.Array) -> jax.Array:
    """The last hidden activation ``[..., hidden[-1]]`` of the hypernetwork (the features its head reads).

    The same function as :class:`HyperNetwork` up to the head: ``hypernet_apply(theta, e) ==
    last_hidden(theta, e) @ head.kernel + head.bias`` (tested). Not defined for a chunked hypernetwork (its
    features differ per chunk).
    """
    if "chunk_embeddings" in theta:
        raise ValueError("last_hidden: a chunked hypernetwork has no per-task features (one per chunk)")
    return _hidden_layers(theta, embedding)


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
