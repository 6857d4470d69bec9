"""Deterministic evaluation on the held-out worlds: the learning curve and the accuracy matrix's rows.

``evaluate(actor_params, task_id) -> metrics`` runs one episode of ``episode_length`` policy steps on each
of ``n_worlds`` fixed evaluation worlds of the task (``worlds.eval_world_index(arange(n_worlds))``, the
reset noise drawn from a key fixed per world), acting with the Gaussian mean, and reports the success rate
as the env defines it (``state.success`` at the end of the episode). Actor params and task id are traced
data: one compiled program serves every task, every method and (vmapped) every seed.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from door_mjx.env import ACTION_DIM, DoorEnv, EnvConfig
from door_mjx.tasks import LEVER
from door_mjx.worlds import eval_world_index
from hnppo_jax.networks import actor_apply


def gaussian_mean_policy(actor_params, obs: jax.Array) -> jax.Array:
    """Our actors' deterministic action: the Gaussian's mean."""
    return actor_apply(actor_params, obs)[0]


def gaussian_sample_policy(actor_params, obs: jax.Array, key: jax.Array) -> jax.Array:
    """A draw from our actors' Gaussian (what the policy does while it trains)."""
    mean, log_std = actor_apply(actor_params, obs)
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def make_evaluate(env_config: EnvConfig, n_worlds: int, eval_seed: int = 0,
                  env: DoorEnv | None = None, policy: Callable = gaussian_mean_policy,
                  stochastic: bool = False) -> Callable:
    """Build ``evaluate(actor_params, task_id) -> metrics`` (a dict of scalars, below).

    ``policy(actor_params, obs [n, obs_dim]) -> action [n, action_dim]`` acts (default: our Gaussian's mean;
    any other policy, e.g. brax's, is scored on the same worlds the same way). ``stochastic=True`` acts with
    :func:`gaussian_sample_policy` instead, its noise drawn from keys fixed by ``eval_seed``.

    ``success``: fraction of worlds whose door reached the success angle; ``door_angle``: mean over worlds
    of the largest |door angle| reached; ``distance``: mean final hook-to-knob distance (continuous
    companions of the success rate); ``lever_angle``: mean over the worlds of the largest |lever angle|
    reached (what the reward's lever term pays, either way; 0 on pull doors, which have no lever);
    ``lever_pressed``: the same for the turn in the pressing direction only (grip down: the latch rises);
    ``latch_cleared``: fraction of lever worlds whose lever was pressed past ``physics.latch_clear_angle``
    at some step (the door is free only then; turning the grip up never frees it; on pull doors 0).
    Together they say where a lever door fails: the hook never reaches the lever (``distance``), reaches it
    but never turns it (``latch_cleared``), or turns it but does not swing the door (``door_angle``).
    ``action_mean`` ``[action_dim]``: the policy's action before the env's clip, averaged over the worlds and
    the second half of the episode (which way the hook pushes once it is at the handle; x first).
    ``nonfinite_resets``: diverged-physics resets during the evaluation.
    """
    if isinstance(n_worlds, bool) or not isinstance(n_worlds, int) or n_worlds < 1:
        raise ValueError(f"n_worlds must be a positive int, got {n_worlds!r}")
    env = DoorEnv(env_config) if env is None else env
    length = env_config.episode_length
    clear = env_config.physics.latch_clear_angle

    def evaluate(actor_params, task_id):
        idx = jnp.arange(n_worlds)
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(eval_seed), i))(idx)
        state = jax.vmap(env.reset, in_axes=(0, None, 0))(keys, task_id, eval_world_index(idx))
        # The action noise has its own stream, so that the reset noise is the deterministic evaluation's.
        noise_key = jax.random.fold_in(jax.random.PRNGKey(eval_seed), 0xFFFFFFFF)  # no world index is this large

        # Pressing the grip down turns the lever by -hinge_side * angle > 0 (the scripted opener's sign).
        press_sign = -state.world.hinge_side.astype(jnp.float32)

        def step(c, t):
            s, max_angle, max_lever, max_press, resets, late_actions = c
            if stochastic:
                action = gaussian_sample_policy(actor_params, s.obs, jax.random.fold_in(noise_key, t))
            else:
                action = policy(actor_params, s.obs)
            late_actions = late_actions + jnp.where(t >= length // 2, jnp.mean(action, 0), 0.0)
            s = jax.vmap(env.step)(s, action)
            max_angle = jnp.maximum(max_angle, jnp.abs(s.metrics["door_angle"]))
            max_lever = jnp.maximum(max_lever, jnp.abs(s.metrics["lever_angle"]))
            max_press = jnp.maximum(max_press, press_sign * s.metrics["lever_angle"])
            return (s, max_angle, max_lever, max_press, resets + s.metrics["nonfinite_resets"], late_actions), None

        zeros = jnp.zeros((n_worlds,), jnp.float32)
        (state, max_angle, max_lever, max_press, resets, late_actions), _ = jax.lax.scan(
            step, (state, zeros, zeros, zeros, zeros, jnp.zeros((ACTION_DIM,), jnp.float32)), jnp.arange(length))
        is_lever = state.world.handle == LEVER
        max_lever = jnp.where(is_lever, max_lever, 0.0)
        max_press = jnp.where(is_lever, max_press, 0.0)
        return {"success": jnp.mean(state.success), "door_angle": jnp.mean(max_angle),
                "distance": jnp.mean(state.metrics["distance"]), "lever_angle": jnp.mean(max_lever),
                "lever_pressed": jnp.mean(max_press),
                "latch_cleared": jnp.mean((is_lever & (max_press > clear)).astype(jnp.float32)),
                "action_mean": late_actions / (length - length // 2),
                "nonfinite_resets": jnp.sum(resets)}

    return evaluate


def make_train_world_success(env: DoorEnv, n_worlds: int, policy: Callable = gaussian_mean_policy) -> Callable:
    """Build ``success(actor_params, task_id, key) -> scalar``: the deterministic policy's success rate over
    ``n_worlds`` episodes on worlds drawn from the task's *training* pool (``env.reset`` without a world
    index, worlds and reset noise from ``key``).

    What a trainer may look at before it trains a task (the held-out worlds of :func:`make_evaluate` stay
    for the reported numbers): the gated task starts (``transfer-gated``, ``embedding-gated``) use it to
    ask whether the previous task's network already opens the new door.
    """
    if isinstance(n_worlds, bool) or not isinstance(n_worlds, int) or n_worlds < 1:
        raise ValueError(f"n_worlds must be a positive int, got {n_worlds!r}")

    def success(actor_params, task_id, key):
        state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, n_worlds), task_id)

        def step(s, _):
            return jax.vmap(env.step)(s, policy(actor_params, s.obs)), None

        state, _ = jax.lax.scan(step, state, None, length=env.config.episode_length)
        return jnp.mean(state.success)

    return success
