"""PPO pieces shared by HN-PPO and the plain-PPO baselines: GAE, losses, normalizers.

All functions are pure and shape-polymorphic so a trainer can put them inside one ``lax.scan`` and vmap
over seeds. Rollout arrays are time-major ``[T, n_envs]``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from hnppo_jax.networks import actor_apply, critic_apply, gaussian_entropy, gaussian_log_prob

VALUE_LOSS_FORMS = ("max", "clipped_mse")


@dataclasses.dataclass(frozen=True)
class PPOLossConfig:
    """Coefficients of ``policy_loss + vf_coef * value_loss - ent_coef * entropy``.

    ``value_loss="max"``: standard PPO ``0.5 * max((v-R)^2, (v_clipped-R)^2)``;
    ``"clipped_mse"``: the HN-PPO reference ``0.5 * (v_clipped - R)^2`` (no max with the unclipped term).
    ``value_clip=None`` uses ``clip_eps`` (the reference clips the value by the same parameter).
    ``normalize_advantages``: normalize the advantages inside the loss (per minibatch). The reference
    normalizes over the whole rollout instead (do that with :func:`normalize_advantages` before batching).
    ``mean_bound_coef``: adds ``mean_bound_coef * mean(relu(|mu| - 1)^2)``, a penalty on the Gaussian mean
    ``mu`` outside the env's action box [-1, 1] (0: off, the exact loss above). The env clips actions to the
    box, so a mean past it makes most draws the same bound and the gradient that would bring it back
    vanishes; docs/DECISIONS.md, "Keeping the mean inside the action box".
    """

    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    value_loss: str = "max"
    value_clip: float | None = None
    normalize_advantages: bool = False
    mean_bound_coef: float = 0.0

    def __post_init__(self):
        if not self.clip_eps > 0:
            raise ValueError(f"PPOLossConfig.clip_eps must be > 0, got {self.clip_eps}")
        if self.vf_coef < 0:
            raise ValueError(f"PPOLossConfig.vf_coef must be >= 0, got {self.vf_coef}")
        if self.ent_coef < 0:
            raise ValueError(f"PPOLossConfig.ent_coef must be >= 0, got {self.ent_coef}")
        if self.value_loss not in VALUE_LOSS_FORMS:
            raise ValueError(f"PPOLossConfig.value_loss must be one of {VALUE_LOSS_FORMS}, got {self.value_loss!r}")
        if not self.mean_bound_coef >= 0:  # also refuses NaN
            raise ValueError(f"PPOLossConfig.mean_bound_coef must be >= 0, got {self.mean_bound_coef}")
        if self.value_clip is not None and not self.value_clip > 0:
            raise ValueError(f"PPOLossConfig.value_clip must be > 0 or None, got {self.value_clip}")

    @property
    def effective_value_clip(self) -> float:
        return self.clip_eps if self.value_clip is None else self.value_clip


@struct.dataclass
class PPOBatch:
    """One (mini)batch of rollout samples, flat ``[B, ...]``."""

    obs: jax.Array
    actions: jax.Array
    old_log_probs: jax.Array
    old_values: jax.Array
    advantages: jax.Array
    returns: jax.Array


# --------------------------------------------------------------------------------------------- GAE


def compute_gae(rewards: jax.Array, values: jax.Array, next_values: jax.Array, dones: jax.Array,
                truncated: jax.Array, gamma: float, gae_lambda: float) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with time-limit truncation. Inputs are time-major ``[T, ...]``.

    Args:
      rewards: r_t.
      values: V(s_t).
      next_values: V(s_{t+1}) of the true next observation: at an episode end this is the value of that
        episode's final observation (before any auto-reset), elsewhere it equals ``values[t + 1]``.
      dones: the episode ended at step t (for any reason, time limit included).
      truncated: the episode ended at step t because of the time limit.

    A truncation bootstraps from the final observation's value (the state was not terminal); a true
    terminal bootstraps 0; the recursion is cut at every episode end so nothing flows across the boundary
    into the next episode. Returns ``(advantages, returns = advantages + values)``.
    """
    ended = jnp.logical_or(dones, truncated)
    terminal = jnp.logical_and(ended, jnp.logical_not(truncated))
    not_terminal = 1.0 - terminal.astype(values.dtype)
    continues = 1.0 - ended.astype(values.dtype)
    deltas = rewards + gamma * not_terminal * next_values - values

    def backward(carry, x):
        delta, cont = x
        adv = delta + gamma * gae_lambda * cont * carry
        return adv, adv

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, continues), reverse=True)
    return advantages, advantages + values


def normalize_advantages(advantages: jax.Array, eps: float = 1e-8) -> jax.Array:
    """``(A - mean) / (std + eps)`` over all entries (population std)."""
    return (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + eps)


# --------------------------------------------------------------------------------------------- losses


def clipped_surrogate_loss(log_probs: jax.Array, old_log_probs: jax.Array, advantages: jax.Array,
                           clip_eps: float) -> jax.Array:
    """``-mean(min(r A, clip(r, 1 +- eps) A))`` with ``r = exp(logp - logp_old)``."""
    ratio = jnp.exp(log_probs - old_log_probs)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    return -jnp.mean(jnp.minimum(unclipped, clipped))


def value_loss_max(values: jax.Array, old_values: jax.Array, returns: jax.Array, clip: float) -> jax.Array:
    """Standard PPO: ``0.5 * mean(max((v - R)^2, (v_old + clip(v - v_old, +-c) - R)^2))``."""
    clipped = old_values + jnp.clip(values - old_values, -clip, clip)
    return 0.5 * jnp.mean(jnp.maximum((values - returns) ** 2, (clipped - returns) ** 2))


def value_loss_clipped_mse(values: jax.Array, old_values: jax.Array, returns: jax.Array,
                           clip: float) -> jax.Array:
    """HN-PPO reference: ``0.5 * mean((v_old + clip(v - v_old, +-c) - R)^2)`` (no max)."""
    clipped = old_values + jnp.clip(values - old_values, -clip, clip)
    return 0.5 * jnp.mean((clipped - returns) ** 2)


def ppo_loss(actor_params: Any, critic_params: Any, batch: PPOBatch,
             config: PPOLossConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total PPO loss and its parts. Signature matches the ``loss_fn`` the update steps take."""
    mean, log_std = actor_apply(actor_params, batch.obs)
    log_probs = gaussian_log_prob(mean, log_std, batch.actions)
    entropy = jnp.mean(gaussian_entropy(log_std))
    advantages = batch.advantages
    if config.normalize_advantages:
        advantages = normalize_advantages(advantages)
    policy_loss = clipped_surrogate_loss(log_probs, batch.old_log_probs, advantages, config.clip_eps)
    values = critic_apply(critic_params, batch.obs)
    value_fn = value_loss_max if config.value_loss == "max" else value_loss_clipped_mse
    value_loss = value_fn(values, batch.old_values, batch.returns, config.effective_value_clip)
    total = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
    if config.mean_bound_coef > 0:  # a Python branch: with 0 the loss is bit-for-bit the plain one
        total = total + config.mean_bound_coef * mean_bound_penalty(mean)
    approx_kl = jnp.mean(batch.old_log_probs - log_probs)
    clip_frac = jnp.mean((jnp.abs(jnp.exp(log_probs - batch.old_log_probs) - 1.0) > config.clip_eps)
                         .astype(jnp.float32))
    return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
                   "approx_kl": approx_kl, "clip_frac": clip_frac}


def mean_bound_penalty(mean: jax.Array, bound: float = 1.0) -> jax.Array:
    """``mean(relu(|mean| - bound)^2)``: zero inside the action box, quadratic outside."""
    return jnp.mean(jnp.square(jax.nn.relu(jnp.abs(mean) - bound)))


def make_ppo_loss(config: PPOLossConfig) -> Callable:
    """``loss_fn(actor_params, critic_params, batch) -> (loss, aux)`` for the update steps."""
    return lambda actor_params, critic_params, batch: ppo_loss(actor_params, critic_params, batch, config)


# --------------------------------------------------------------------------------------------- normalizers


@struct.dataclass
class RunningMeanStd:
    """Running mean/variance (parallel-update form of OpenAI baselines; count starts at 1e-4)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def running_mean_std_init(shape: tuple[int, ...] = ()) -> RunningMeanStd:
    return RunningMeanStd(mean=jnp.zeros(shape, jnp.float32), var=jnp.ones(shape, jnp.float32),
                          count=jnp.asarray(1e-4, jnp.float32))


def running_mean_std_update(rms: RunningMeanStd, batch: jax.Array) -> RunningMeanStd:
    """Fold a batch (leading axis = samples) into the running moments (Chan et al.'s parallel formula)."""
    batch_mean = jnp.mean(batch, axis=0)
    batch_var = jnp.var(batch, axis=0)
    batch_count = jnp.asarray(batch.shape[0], jnp.float32)
    delta = batch_mean - rms.mean
    total = rms.count + batch_count
    mean = rms.mean + delta * batch_count / total
    m2 = rms.var * rms.count + batch_var * batch_count + delta ** 2 * rms.count * batch_count / total
    return RunningMeanStd(mean=mean, var=m2 / total, count=total)


@struct.dataclass
class RewardNormalizerState:
    """Running std of the discounted return; ``returns`` is each env's running discounted return."""

    rms: RunningMeanStd
    returns: jax.Array  # [n_envs]


def reward_normalizer_init(n_envs: int) -> RewardNormalizerState:
    return RewardNormalizerState(rms=running_mean_std_init(), returns=jnp.zeros((n_envs,), jnp.float32))


def reward_normalizer_update(state: RewardNormalizerState, rewards: jax.Array, dones: jax.Array,
                             gamma: float, clip: float = 10.0,
                             eps: float = 1e-8) -> tuple[RewardNormalizerState, jax.Array]:
    """One env step of the reference's reward scaling (baselines ``VecNormalize``).

    ``ret = gamma * ret + r``; the running variance is updated with ``ret`` over the env batch; the reward
    is divided by ``sqrt(var + eps)`` (not centered) and clipped to ``+-clip``; ``ret`` restarts at 0 where
    the episode ended. ``rewards``/``dones`` are ``[n_envs]``.
    """
    returns = state.returns * gamma + rewards
    rms = running_mean_std_update(state.rms, returns)
    normalized = jnp.clip(rewards / jnp.sqrt(rms.var + eps), -clip, clip)
    returns = jnp.where(dones, 0.0, returns)
    return RewardNormalizerState(rms=rms, returns=returns), normalized


@struct.dataclass
class ObsNormalizerState:
    rms: RunningMeanStd


def obs_normalizer_init(obs_dim: int) -> ObsNormalizerState:
    return ObsNormalizerState(rms=running_mean_std_init((obs_dim,)))


def obs_normalize(state: ObsNormalizerState, obs: jax.Array, clip: float = 10.0, eps: float = 1e-8) -> jax.Array:
    """Normalize with the current statistics (no update): ``clip((obs - mean) / sqrt(var + eps))``."""
    return jnp.clip((obs - state.rms.mean) / jnp.sqrt(state.rms.var + eps), -clip, clip)


def obs_normalizer_update(state: ObsNormalizerState, obs: jax.Array, clip: float = 10.0,
                          eps: float = 1e-8) -> tuple[ObsNormalizerState, jax.Array]:
    """Update the statistics with a batch ``[n_envs, obs_dim]``, then normalize it (baselines order).

    Optional: the reference uses no observation normalization.
    """
    state = ObsNormalizerState(rms=running_mean_std_update(state.rms, obs))
    return state, obs_normalize(state, obs, clip, eps)
