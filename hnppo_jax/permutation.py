"""``jax.random.permutation(key, n)``'s numbers, drawn with single-operand sorts.

jax draws a permutation of ``arange(n)`` by sorting it by fresh random 32-bit keys in
``ceil(3 ln n / ln(2**32 - 1))`` rounds with a stable key-value sort. On XLA's CPU backend a key-value
sort of 16,384 elements costs about five single-operand sorts of the same keys, and the trainer draws one
permutation of its batch per epoch, so the epochs' shuffles were 38% of the cpu preset's update
(docs/DECISIONS.md, "The epoch permutation"). Here each round's stable argsort is two single-operand
sorts: the keys, then every element's count of smaller keys times ``n`` plus its own index. Those
composites are distinct, so any sort orders them as a stable sort orders the keys, ties by index.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# A composite count * n + index must fit in uint32: count and index are below n.
MAX_N = 1 << 16


def stable_argsort_u32(keys: jax.Array) -> jax.Array:
    """The order a stable sort puts 1-d uint32 ``keys`` in (equal keys by index), as int32 indices."""
    n = keys.shape[0]
    if n > MAX_N:
        raise ValueError(f"stable_argsort_u32 takes at most {MAX_N} keys, got {n}")
    smaller = jnp.searchsorted(jnp.sort(keys), keys, side="left").astype(jnp.uint32)
    composite = smaller * jnp.uint32(n) + jnp.arange(n, dtype=jnp.uint32)
    return (jnp.sort(composite) % jnp.uint32(n)).astype(jnp.int32)


def permutation(key: jax.Array, n: int) -> jax.Array:
    """A random permutation of ``arange(n)``, equal to ``jax.random.permutation(key, n)`` (the tests check
    it against the installed jax). Sizes above MAX_N take jax's own."""
    if n > MAX_N:
        return jax.random.permutation(key, n)
    rounds = math.ceil(3 * math.log(max(1, n)) / math.log(2**32 - 1))
    x = jnp.arange(n)
    for _ in range(rounds):
        key, sub = jax.random.split(key)
        x = x[stable_argsort_u32(jax.random.bits(sub, (n,), jnp.uint32))]
    return x
