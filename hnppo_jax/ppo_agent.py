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
    # The fine-tuning methods' copy of the network each task ended with ([slots] stacked actor and critic
    # trees) and the slot being trained; None for a new agent per task (plain PPO).
    stored_actor: Any = None
    stored_critic: Any = None
    position: Any = None


def make_ppo_optimizer(config: PPOAgentConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                       make_adam(config.lr, eps=config.adam_eps, flavor=config.adam_flavor))


def ppo_agent_init(key: jax.Array, config: PPOAgentConfig, stored_slots: int = 0) -> PPOAgentState:
    """A fresh agent; ``stored_slots`` > 0 adds room for one copy of its network per task slot (zeros)."""
    actor_key, critic_key = jax.random.split(key)
    return _agent(init_actor(actor_key, config.network), init_critic(critic_key, config.network), config,
                  stored_slots)


def _agent(actor, critic, config, stored_slots):
    opt_state = make_ppo_optimizer(config).init((actor, critic))
    stack = lambda tree: jax.tree_util.tree_map(lambda x: jnp.zeros((stored_slots,) + x.shape, x.dtype), tree)  # noqa: E731
    return PPOAgentState(actor=actor, critic=critic, opt_state=opt_state, skipped_steps=jnp.zeros((), jnp.int32),
                         stored_actor=stack(actor) if stored_slots else None,
                         stored_critic=stack(critic) if stored_slots else None,
                         position=jnp.zeros((), jnp.int32) if stored_slots else None)


# The HN-PPO key layout (hnppo.hnppo_init, hypernet.hypernet_init's bias init, make_agent's begin and
# hnppo.start_task): ppo-stored draws its networks from the keys hnppo-fc draws its generated ones from.


def hn_layout_init(key: jax.Array, config: PPOAgentConfig, stored_slots: int) -> PPOAgentState:
    """The agent whose actor is the one hnppo-fc's bias init generates from ``key`` (its first task's
    network) and whose critic is hnppo-fc's fresh critic at init."""
    theta_key, critic_key = jax.random.split(key)
    _, target_key = jax.random.split(theta_key)
    actor = init_actor(jax.random.split(target_key)[0], config.network)
    return _agent(actor, init_critic(critic_key, config.network), config, stored_slots)


def finetune_begin(state: PPOAgentState, slot, key: jax.Array, config: PPOAgentConfig, start: str = "previous",
                   source=None, fresh_critic: bool = False, critic_at_first: bool = False,
                   start_keep: float = 0.5) -> PPOAgentState:
    """The fine-tuning agent's start of the task in ``slot`` (traced): the network the agent holds is
    stored as slot - 1's copy (it is the one the previous task ended with), then the task begins from
    that copy, or from ``source``'s (an earlier slot, traced), as ``start`` says:

    - ``previous``: the network as it is (fine-tuning);
    - ``previous-output-reset``: the actor's output layer (mean weight and bias, log-std) at a fresh PPO
      init (Nikishin et al. 2022's last-layer reset);
    - ``previous-shrink-perturb``: every actor number ``start_keep * network + (1 - start_keep) * fresh``
      (Ash & Adams 2020).

    ``fresh_critic``: the critic starts at a fresh PPO init at every task after the first
    (``critic_at_first``: at the first too, as hnppo-fc's). The first slot keeps the initial network
    whatever the start. Adam restarts. The fresh draws use HN-PPO's start keys (hnppo.start_task).
    """
    _, k_start = jax.random.split(key)
    _, critic_key = jax.random.split(k_start)
    slot = jnp.asarray(slot, jnp.int32)
    prev = jnp.maximum(slot - 1, 0)
    put = lambda stack, tree: jax.tree_util.tree_map(  # noqa: E731
        lambda st, x: jnp.where(slot > 0, st.at[prev].set(x), st), stack, tree)
    stored_actor, stored_critic = put(state.stored_actor, state.actor), put(state.stored_critic, state.critic)
    take = lambda stack: jax.tree_util.tree_map(lambda st: st[prev if source is None else source], stack)  # noqa: E731
    later = slot > 0
    pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(later, x, y), a, b)  # noqa: E731
    actor = pick(take(stored_actor), state.actor)
    critic = pick(take(stored_critic), state.critic)
    if start != "previous":
        fresh = init_actor(jax.random.split(jax.random.fold_in(critic_key, 1))[0], config.network)
        if start == "previous-output-reset":
            reset = {**actor, "mean": fresh["mean"], "log_std": fresh["log_std"]}
        elif start == "previous-shrink-perturb":
            reset = jax.tree_util.tree_map(lambda a, f: start_keep * a + (1.0 - start_keep) * f, actor, fresh)
        else:
            raise ValueError(f"finetune_begin: unknown start {start!r}")
        actor = pick(reset, actor)
    if fresh_critic:
        new_critic = init_critic(critic_key, config.network)
        critic = new_critic if critic_at_first else pick(new_critic, critic)
    return state.replace(actor=actor, critic=critic, opt_state=make_ppo_optimizer(config).init((actor, critic)),
                         stored_actor=stored_actor, stored_critic=stored_critic, position=slot)


def finetune_params(state: PPOAgentState, slot) -> tuple[Params, Params]:
    """``(actor, critic)`` of ``slot``: its stored copy for a slot before the current one, else the
    current network (a later slot has not been trained: the current network is what acts there)."""
    slot = jnp.asarray(slot, jnp.int32)
    earlier = slot < state.position
    take = lambda stack, now: jax.tree_util.tree_map(  # noqa: E731
        lambda st, x: jnp.where(earlier, st[jnp.clip(slot, 0, st.shape[0] - 1)], x), stack, now)
    return take(state.stored_actor, state.actor), take(state.stored_critic, state.critic)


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
