"""Plain PPO agent (no hypernetwork) for the baselines: PPO (new agent per task) and PPO-finetuning.

Actor and critic are plain MLPs (:func:`networks.init_actor`, :func:`networks.init_critic`) trained by one
optax chain: global-norm clipping (0.5) then Adam (lr 1e-3), the reference baseline settings. It uses the
same loss pieces and the same non-finite skip as HN-PPO.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from hnppo_jax.guards import tree_select
from hnppo_jax.networks import NetworkSpec, Params, init_actor, init_critic
from hnppo_jax.optim import ADAM_FLAVORS, make_adam
from hnppo_jax.ppo import PPOLossConfig, make_ppo_loss

PPO_BASELINE_LOSS = PPOLossConfig(clip_eps=0.2, vf_coef=0.5, ent_coef=0.0, value_loss="max")


@dataclasses.dataclass(frozen=True)
class PPOAgentConfig:
    network: NetworkSpec = NetworkSpec()
    lr: float = 1e-3
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    adam_flavor: str = "torch"
    loss: PPOLossConfig = PPO_BASELINE_LOSS

    def __post_init__(self):
        if not isinstance(self.network, NetworkSpec):
            raise ValueError(f"PPOAgentConfig.network must be a NetworkSpec, got {type(self.network).__name__}")
        if not self.lr > 0:
            raise ValueError(f"PPOAgentConfig.lr must be > 0, got {self.lr}")
        if not self.max_grad_norm > 0:
            raise ValueError(f"PPOAgentConfig.max_grad_norm must be > 0, got {self.max_grad_norm}")
        if self.adam_eps < 0:
            raise ValueError(f"PPOAgentConfig.adam_eps must be >= 0, got {self.adam_eps}")
        if self.adam_flavor not in ADAM_FLAVORS:
            raise ValueError(f"PPOAgentConfig.adam_flavor must be one of {ADAM_FLAVORS}, got {self.adam_flavor!r}")
        if not isinstance(self.loss, PPOLossConfig):
            raise ValueError(f"PPOAgentConfig.loss must be a PPOLossConfig, got {type(self.loss).__name__}")


@struct.dataclass
class PPOAgentState:
    actor: Params
    critic: Params
    opt_state: Any
    skipped_steps: jax.Array  # int32


def make_ppo_optimizer(config: PPOAgentConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                       make_adam(config.lr, eps=config.adam_eps, flavor=config.adam_flavor))


def ppo_agent_init(key: jax.Array, config: PPOAgentConfig) -> PPOAgentState:
    actor_key, critic_key = jax.random.split(key)
    actor = init_actor(actor_key, config.network)
    critic = init_critic(critic_key, config.network)
    opt_state = make_ppo_optimizer(config).init((actor, critic))
    return PPOAgentState(actor=actor, critic=critic, opt_state=opt_state, skipped_steps=jnp.zeros((), jnp.int32))


def ppo_agent_reset_optimizer(state: PPOAgentState, config: PPOAgentConfig) -> PPOAgentState:
    """Keep the networks, restart Adam (e.g. at a task boundary of PPO-finetuning, if wanted)."""
    return state.replace(opt_state=make_ppo_optimizer(config).init((state.actor, state.critic)))


def make_ppo_update_step(config: PPOAgentConfig, loss_fn: Callable | None = None) -> Callable:
    """``update_step(state, batch) -> (state, metrics)``; ``loss_fn(actor, critic, batch) -> (loss, aux)``."""
    optimizer = make_ppo_optimizer(config)
    loss_fn = make_ppo_loss(config.loss) if loss_fn is None else loss_fn

    def update_step(state: PPOAgentState, batch: Any) -> tuple[PPOAgentState, dict]:
        (loss, aux), grads = jax.value_and_grad(
            lambda p: loss_fn(p[0], p[1], batch), has_aux=True)((state.actor, state.critic))
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, (state.actor, state.critic))
        actor, critic = optax.apply_updates((state.actor, state.critic), updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        stepped = state.replace(actor=actor, critic=critic, opt_state=opt_state)
        new_state = tree_select(finite, stepped, state)
        nonfinite = jnp.logical_not(finite).astype(jnp.int32)
        new_state = new_state.replace(skipped_steps=state.skipped_steps + nonfinite)
        return new_state, {"loss": loss, **aux, "grad_norm": grad_norm, "nonfinite": nonfinite}

    return update_step
