"""The hypernetwork's head stepped in output space: the ``output`` update rule of HN-PPO.

Why. Under the paper's rule every hypernetwork entry gets its own Adam step. For the head, whose gradient
on one task is the rank-one ``h_T (x) g`` (``h_T``: the task's last hidden features, ReLU so >= 0), Adam's
per-entry normalization turns that into about ``sign(h_T) (x) sign(g)``: a step that moves every task whose
features share ``h_T``'s support by as much as it moves task T (all of them, since ReLU features are
non-negative), at a pace set by ``||h||_1`` rather than by the configured rate. The output regularizer then
spends each step pulling the earlier tasks back (docs/REFERENCE.md, section 7; issue "HN-PPO learns every door at plain
PPO's pace").

What. The generated network is the head's linear function of the features, ``out_s = h_s K + b`` for every
task slot s, so the head can be stepped in the generated network's own coordinates:

1. ``u``: the step PPO's optimizer (clip, then Adam at PPO's rate, its state over the generated numbers)
   takes on the gradient w.r.t. task T's generated network. The current task moves at PPO's pace by
   construction.
2. The output regularizer at the lookahead point, ``sum_t<T ||Theta_t - h(e_t, theta + dTheta)||^2``, is
   quadratic and linear in the head's part of dTheta; the head step is the smallest (Frobenius) change of
   ``[K; b]`` that makes it zero while task T's output moves by exactly ``u``:

       [dK; db] = Ht^T (Ht Ht^T + ridge)^-1 D,   Ht = [h_s, 1] for the active slots s <= T,
       D_T = u,   D_t = Theta_t - out_t   (t < T: restore the recorded targets).

   Each row of ``D`` is met up to the ridge (kept tiny, relative to the features' Gram matrix), so what
   earlier tasks hold does not drift over thousands of steps: it is restored to the recorded targets at
   every step rather than corrected by a gradient.

The hidden layers and the embeddings are not stepped under this rule: they are the fixed features that
tell tasks apart, and a change of them would be re-absorbed by the head's solve anyway (task T's output
moves by ``u`` whatever the features do). The idea of stepping only within the earlier tasks' null space is
the one of Orthogonal Weight Modification (Zeng et al., 2019) and Gradient Projection Memory (Saha et al.,
ICLR 2021); here it is exact, because the head is linear in the features and there are at most
``max_tasks`` constraints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def spd_solve(gram: jax.Array, rhs: jax.Array) -> jax.Array:
    """``gram^-1 @ rhs`` for a small symmetric positive-definite ``gram [S, S]`` (``rhs [S, n]``).

    A Cholesky factorization unrolled in plain jnp (S is ``max_tasks``, about 6). Why not
    ``jnp.linalg.solve``: on CPU it is a LAPACK custom call, and batched LAPACK calls under ``vmap`` (seeds)
    can deadlock XLA:CPU's 2-thread pool (see ``networks.orthogonal``).
    """
    s = gram.shape[0]
    chol = [[None] * s for _ in range(s)]
    for i in range(s):
        for j in range(i + 1):
            acc = gram[i, j] - sum((chol[i][k] * chol[j][k] for k in range(j)), jnp.zeros((), gram.dtype))
            chol[i][j] = jnp.sqrt(jnp.maximum(acc, 1e-30)) if i == j else acc / chol[j][j]
    y = []  # forward: L y = rhs
    for i in range(s):
        acc = rhs[i] - sum((chol[i][k] * y[k] for k in range(i)), jnp.zeros_like(rhs[i]))
        y.append(acc / chol[i][i])
    x = [None] * s  # backward: L^T x = y
    for i in reversed(range(s)):
        acc = y[i] - sum((chol[k][i] * x[k] for k in range(i + 1, s)), jnp.zeros_like(rhs[i]))
        x[i] = acc / chol[i][i]
    return jnp.stack(x)


def augmented_features(features: jax.Array, active: jax.Array) -> jax.Array:
    """``[h_s, 1]`` per slot ``[S, H+1]``, zero rows for the inactive slots: the head's input rows that a
    head step may be built from (the step is ``augmented^T coef``)."""
    act = active.astype(features.dtype)
    return jnp.concatenate([features, jnp.ones_like(features[:, :1])], axis=1) * act[:, None]


def head_coefficients(aug: jax.Array, active: jax.Array, desired: jax.Array,
                      ridge: float = 1e-6) -> tuple[jax.Array, jax.Array]:
    """``(coef [S, n], gram [S, S])`` of the minimum-norm head step ``aug^T coef`` that changes each active
    slot's output by ``desired`` (up to the ridge); ``gram @ coef`` is the change they get.

    Split from :func:`solve_head_step` so that a caller whose features stay fixed over many steps can add
    up the small ``coef`` and apply ``aug^T sum(coef)`` to the head once (:func:`hnppo_jax.hnppo.
    make_head_session`): the step is linear in ``coef``.
    """
    act = active.astype(aug.dtype)
    gram = aug @ aug.T
    scale = jnp.sum(jnp.diag(gram)) / jnp.maximum(jnp.sum(act), 1.0)
    coef = spd_solve(gram + jnp.diag(jnp.where(active, ridge * scale, 1.0)), desired * act[:, None])
    return coef, gram


def solve_head_step(features: jax.Array, active: jax.Array, desired: jax.Array,
                    ridge: float = 1e-6) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The minimum-norm head change ``(dK [H, n], db [n])`` with ``h_s dK + db = desired_s`` for active s.

    Args:
      features: ``[S, H]`` last hidden features of every task slot.
      active: ``[S]`` bool, the slots constrained this step (the earlier tasks and the current one); the
        other slots are neither constrained nor moved on purpose.
      desired: ``[S, n]`` output change wanted per slot (rows of inactive slots are ignored).
      ridge: relative Tikhonov term (times the mean diagonal of the active Gram matrix); keeps the solve
        finite when two slots' features are nearly parallel.

    Returns ``(dK, db, achieved)``, ``achieved [S, n]`` the output change each active slot actually gets
    (``desired`` up to the ridge; zero rows for the inactive slots), computed from the small Gram matrix.
    """
    aug = augmented_features(features, active)
    coef, gram = head_coefficients(aug, active, desired, ridge)
    step = aug.T @ coef  # [H+1, n]
    return step[:-1], step[-1], gram @ coef
