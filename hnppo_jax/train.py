"""The continual-learning trainer: one compiled program per task step, task id and agent as data.

PureJaxRL style: ``make_*`` builders return pure functions; jit / vmap (over seeds) happen outside.

- :func:`make_train_task` -> ``train_task(agent_state, task_id, key) -> (agent_state, metrics)``: one task as
  one ``lax.scan`` over evaluation periods, each a ``lax.scan`` over ``eval_every`` PPO updates followed by a
  deterministic evaluation on the held-out worlds (the learning curve).
- The CLI runs the same pieces split at the evaluation points so it can print progress from the host:
  :func:`make_begin_task` (agent task start + env reset), :func:`make_train_chunk` (``eval_every`` updates,
  one compiled program reused for every chunk of every task) and :func:`evaluate.make_evaluate`.
- One update (:func:`make_update`) is :func:`make_rollout` (collect a batch with fixed actor and critic)
  followed by :func:`make_learn` (GAE and the agent's minibatch steps on that batch); both are public so
  that they can also be run (and timed) alone.

One PPO update: a rollout ``lax.scan`` of ``rollout_steps`` over ``num_envs`` envs with
``env.auto_reset_step``; running reward normalization (divide by the running std of the discounted return,
clip +-``reward_clip``); GAE where every episode end is a time-limit truncation bootstrapped with the value
of the episode's final observation; advantages normalized over the whole rollout; ``epochs`` x
``minibatches`` minibatch steps of the agent's update (which skips and counts non-finite steps).

Agents ("slots"): an HN-PPO agent stores one embedding per slot; the trainer uses the task's *position in
the sequence* as its slot (so the regularizer's targets and its 1/T are over the tasks trained before, for
any sequence such as 0,2,3), and passes the task id to the env. ``hnppo-fresh`` (a new agent per task)
always trains slot 0.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from door_mjx.env import ACTION_DIM, DoorEnv, EnvConfig, EnvState
from door_mjx.tasks import NUM_TASKS
from hnppo_jax import evaluate as evaluate_lib
from hnppo_jax.hnppo import (GATED_STARTS, HNPPOConfig, hnppo_init, make_head_session, make_update_step, start_task,
                             task_params)
from hnppo_jax.networks import actor_apply, critic_apply, gaussian_log_prob, gaussian_sample
from hnppo_jax.permutation import permutation
from hnppo_jax.ppo import (PPOBatch, RewardNormalizerState, compute_gae, normalize_advantages,
                           reward_normalizer_init, reward_normalizer_update)
from hnppo_jax.ppo_agent import (PPOAgentConfig, finetune_begin, finetune_params, hn_layout_init,
                                 make_ppo_update_step, ppo_agent_init, ppo_agent_reset_optimizer)
from hnppo_jax.protocol import TaskProtocol

from hnppo_jax.methods import FINETUNE_METHODS, FRESH_CRITIC, FRESH_PER_TASK, HN_METHODS, METHODS  # noqa: F401


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One study's hyperparameters (defaults: the paper's budgets, see experiments/presets.py).

    ``updates_per_task[t]``: the PPO updates on task id ``t`` (each ``num_envs * rollout_steps`` policy
    steps), a multiple of ``eval_every`` (the learning-curve period and the host-side chunk); what runs,
    after the protocol's budget scale. ``protocol``: the task protocol (:mod:`hnppo_jax.protocol`: early
    end, stall restarts, critic reset). ``ppo`` holds the plain-PPO agents' settings, ``hnppo`` the HN-PPO
    ones (its ``generated_critic`` is set from the method).

    Methods: ``ppo`` (a new agent per task), ``ppo-finetune`` (one agent through the sequence, its Adam
    restarted at every task, a copy of its network kept per task for the protocol's restarts; scored with
    the current agent), ``ppo-stored`` (the same fine-tuning scored with each task's own copy, the
    perfect-memory reference; its keys are laid out as hnppo-fc's so that the two are one computation up
    to rounding, docs/DECISIONS.md "The stored-network reference"), ``hnppo-fresh``, ``hnppo``, ``hnppo-fc``.

    ``noise_correlation`` (rho): the rollout's exploration noise. 0 (the reference) draws each step's
    standard-normal noise independently; rho > 0 makes each env's noise an AR(1) process within an episode,
    ``eps_t = rho eps_(t-1) + sqrt(1 - rho^2) z_t`` (a fresh draw at each episode start), still N(0, 1) at
    every step (temporally correlated exploration: DDPG's OU noise, Raffin et al.'s gSDE).
    """

    method: str = "hnppo"
    env: EnvConfig = EnvConfig()
    hnppo: HNPPOConfig = HNPPOConfig()
    ppo: PPOAgentConfig = PPOAgentConfig()
    num_envs: int = 8
    rollout_steps: int = 4096
    updates_per_task: tuple[int, ...] = (366, 366, 366, 366, 732, 732)
    epochs: int = 10
    minibatches: int = 256
    eval_every: int = 6
    eval_worlds: int = 100
    gamma: float = 0.99
    gae_lambda: float = 0.95
    reward_clip: float = 10.0
    eval_seed: int = 0
    noise_correlation: float = 0.0
    protocol: TaskProtocol = TaskProtocol()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        ups = self.updates_per_task
        if isinstance(ups, int):
            ups = (ups,) * NUM_TASKS
        ups = tuple(int(u) for u in ups)
        object.__setattr__(self, "updates_per_task", ups)
        if len(ups) != NUM_TASKS:
            raise ValueError(f"updates_per_task needs {NUM_TASKS} entries (one per task id), got {len(ups)}")
        for name in ("num_envs", "rollout_steps", "epochs", "minibatches", "eval_every", "eval_worlds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if any(u < 1 for u in ups):
            raise ValueError(f"updates per task must be positive, got {ups}")
        bad = [u for u in ups if u % self.eval_every]
        if bad:
            raise ValueError(f"updates per task {ups} must be multiples of eval_every={self.eval_every}")
        if self.batch_size % self.minibatches:
            raise ValueError(f"the batch num_envs*rollout_steps = {self.num_envs}*{self.rollout_steps} = "
                             f"{self.batch_size} does not divide into {self.minibatches} minibatches")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {self.gamma}, {self.gae_lambda}")
        if isinstance(self.noise_correlation, bool) or not (
                isinstance(self.noise_correlation, (int, float)) and 0.0 <= self.noise_correlation < 1.0):
            raise ValueError(f"noise_correlation must be in [0, 1), got {self.noise_correlation!r}")
        if not isinstance(self.protocol, TaskProtocol):
            raise ValueError(f"protocol must be a hnppo_jax.protocol.TaskProtocol, got {type(self.protocol).__name__}")
        if not self.reward_clip > 0:
            raise ValueError(f"reward_clip must be > 0, got {self.reward_clip}")
        if self.is_hn and self.hnppo.max_tasks < NUM_TASKS:
            raise ValueError(f"hnppo.max_tasks must be >= {NUM_TASKS}")
        if self.method == "hnppo-fresh" and self.hnppo.task_start in GATED_STARTS:
            raise ValueError("hnppo-fresh starts a new agent at every task: there is no previous network for "
                             f"task_start={self.hnppo.task_start!r} to keep")
        if self.method == "hnppo-fresh" and self.hnppo.critic_start == "reset":
            raise ValueError("hnppo-fresh starts a new agent (and critic) at every task: critic_start='reset' "
                             "has nothing to reset")
        want_generated = self.method != "hnppo-fc"
        if self.is_hn and self.hnppo.generated_critic != want_generated:
            object.__setattr__(self, "hnppo", dataclasses.replace(self.hnppo, generated_critic=want_generated))
        if self.method == "hnppo":  # the generated critic's reset is the protocol's decision
            if self.protocol.critic_reset and self.hnppo.critic_start != "reset":
                object.__setattr__(self, "hnppo", dataclasses.replace(self.hnppo, critic_start="reset"))
            elif not self.protocol.critic_reset and self.hnppo.critic_start == "reset":
                raise ValueError("hnppo's critic reset is the protocol's: use a protocol with critic_reset=True, "
                                 "not HNPPOConfig.critic_start='reset'")
        self.protocol.check_method(self.method, self.task_start)
        for start in (self.protocol.restart_start, self.protocol.pull_restart_start):
            if start is not None and self.is_hn:
                dataclasses.replace(self.hnppo, task_start=start)  # HNPPOConfig's own checks

    @property
    def task_start(self) -> str:
        """The method's own start of a new task: HN-PPO's ``hnppo.task_start``, ``previous`` for the
        fine-tuning methods, ``fresh`` for a new agent per task."""
        if self.method in FRESH_PER_TASK:
            return "fresh"
        return self.hnppo.task_start if self.is_hn else "previous"

    @property
    def restart_task_start(self) -> str:
        """The task start a stall restart begins with (the protocol's ``restart_start``, else the method's)."""
        return self.protocol.restart_task_start(self.task_start)

    @property
    def scores_by_slot(self) -> bool:
        """Whether R[i][j] reads task min(i, j)'s network (the HN methods that carry one, ppo-stored)."""
        return self.method in ("hnppo", "hnppo-fc", "ppo-stored")

    @property
    def is_hn(self) -> bool:
        return self.method in HN_METHODS

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def steps_per_update(self) -> int:
        return self.batch_size

    def chunks(self, task_id: int) -> int:
        return self.updates_per_task[task_id] // self.eval_every

    def program_key(self) -> "TrainConfig":
        """The fields that shape the compiled chunk program (method -> agent kind; budgets dropped)."""
        kind = "hnppo-fc" if self.method == "hnppo-fc" else ("hnppo" if self.is_hn else "ppo")
        # The chunk program never reads the protocol (the critic reset acts at the task start).
        protocol = TaskProtocol(name="-", critic_reset=kind == "hnppo" and self.protocol.critic_reset)
        return dataclasses.replace(
            self, method=kind, protocol=protocol, updates_per_task=(self.eval_every,) * NUM_TASKS, eval_worlds=1,
            eval_seed=0, hnppo=self.hnppo if self.is_hn else HNPPOConfig(),
            ppo=PPOAgentConfig() if self.is_hn else self.ppo)

    def without_schedule(self) -> "TrainConfig":
        """This config with the protocol's host-side scheduling off (:meth:`TaskProtocol.host_free`): the
        stall restart and the early end shape no compiled program."""
        return dataclasses.replace(self, protocol=self.protocol.host_free())


# --------------------------------------------------------------------------------------------- agents


def _same(state):
    return state


class Agent(NamedTuple):
    """The method-specific pieces, all pure: ``init(key)``, ``begin(state, slot, key, task_id)`` (task start
    of env task ``task_id`` in agent slot ``slot``),
    ``params(state, slot) -> (actor, critic)``, and one rollout's minibatch steps as
    ``open(state) -> working``, ``update(working, batch) -> (working, metrics)`` per minibatch,
    ``close(working) -> state``. ``open``/``close`` are the identity except for HN-PPO's output rule, whose
    steps are summed into the hypernetwork's head once per rollout (:func:`hnppo.make_head_session`)."""

    init: Callable
    begin: Callable
    params: Callable
    update: Callable
    open: Callable = _same
    close: Callable = _same


def make_agent(config: TrainConfig, env: DoorEnv | None = None, start: str | None = None) -> Agent:
    """``env`` is used (built from ``config.env`` when None) only by HN-PPO's gated starts (GATED_STARTS).
    ``start`` (fine-tuning methods; None: ``previous``): the task start ``begin`` makes, one of
    :data:`hnppo_jax.protocol.CARRIED_STARTS` (HN-PPO's comes from ``config.hnppo.task_start``)."""
    method = config.method
    if config.is_hn:
        hc = config.hnppo
        gated = hc.task_start in GATED_STARTS  # TrainConfig refuses them for hnppo-fresh

        @functools.cache  # built at the first trace of a gated begin: the other pieces need no env
        def transfer_success():
            return evaluate_lib.make_train_world_success(DoorEnv(config.env) if env is None else env,
                                                         hc.transfer_worlds)

        def init(key):
            return hnppo_init(key, hc)

        def begin(state, slot, key, task_id, source=None):
            # source (None: slot - 1): the earlier slot whose network the start begins at (restart_source).
            k_init, k_start = jax.random.split(key)
            if method == "hnppo-fresh":
                return start_task(hnppo_init(k_init, hc), 0, k_start, hc)
            if gated:
                # The network the source slot generates is the one the kept start would train from.
                from_slot = jnp.maximum(slot - 1, 0) if source is None else source
                previous_actor, _ = task_params(state, from_slot, hc)
                transfer = transfer_success()(previous_actor, task_id, jax.random.fold_in(k_init, 7))
                return start_task(state, slot, k_start, hc, transfer=transfer, source=source)
            return start_task(state, slot, k_start, hc, source=source)

        def params(state, slot):
            return task_params(state, slot, hc)

        if hc.update_rule == "output":
            open_session, step, close_session = make_head_session(hc)
            return Agent(init, begin, params, step, open_session, close_session)
        return Agent(init, begin, params, make_update_step(hc))

    pc = config.ppo
    if config.method == "ppo":
        def init(key):
            return ppo_agent_init(key, pc)

        def begin(state, slot, key, task_id, source=None):  # a new agent at every task (a restart too)
            return ppo_agent_init(key, pc)

        return Agent(init, begin, lambda state, slot: (state.actor, state.critic), make_ppo_update_step(pc))

    # The fine-tuning methods: one agent, a copy of its network per task (hnppo_jax.ppo_agent.finetune_begin).
    stored = config.method == "ppo-stored"
    n_slots = config.hnppo.max_tasks
    task_start = start or config.task_start
    fresh_critic = stored or config.protocol.critic_reset

    def init(key):
        return (hn_layout_init(key, pc, n_slots) if stored else ppo_agent_init(key, pc, stored_slots=n_slots))

    def begin(state, slot, key, task_id, source=None):
        return finetune_begin(state, slot, key, pc, start=task_start, source=source, fresh_critic=fresh_critic,
                              critic_at_first=stored, start_keep=config.hnppo.start_keep)

    def params(state, slot):
        # ppo-stored scores task j with its own copy; ppo-finetune with the current agent.
        return finetune_params(state, slot) if stored else (state.actor, state.critic)

    return Agent(init, begin, params, make_ppo_update_step(pc))


def agent_slot(config: TrainConfig, position: int) -> int:
    """The agent slot (embedding index) of the task at ``position`` in the sequence."""
    return 0 if config.method == "hnppo-fresh" else position


def skipped_steps(state) -> jax.Array:
    return state.skipped_steps


# --------------------------------------------------------------------------------------------- carry


@struct.dataclass
class TaskCarry:
    """What crosses updates within a task (restarted at every task start)."""

    agent: Any
    env_state: EnvState
    reward_norm: RewardNormalizerState
    key: jax.Array
    noise: Any = None  # [num_envs, action] AR(1) exploration noise when config.noise_correlation > 0


def noise_init(config: "TrainConfig", *batch: int):
    """The carry's exploration-noise state at a task start (None for independent noise); ``batch``: leading
    axes (the seeds)."""
    if config.noise_correlation == 0:
        return None
    return jnp.zeros(batch + (config.num_envs, ACTION_DIM), jnp.float32)


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array  # normalized
    raw_reward: jax.Array
    done: jax.Array
    final_obs: jax.Array
    success: jax.Array
    nonfinite_resets: jax.Array


def seed_key(seed: int) -> jax.Array:
    return jax.random.PRNGKey(seed)


def init_key(key: jax.Array) -> jax.Array:
    """The agent-initialization key of a seed's key."""
    return jax.random.fold_in(key, 1_000)


def task_key(key: jax.Array, task_id) -> jax.Array:
    """The key of one (seed, task): derived, never carried from an earlier task (resume-safe)."""
    return jax.random.fold_in(jax.random.fold_in(key, 2_000), task_id)


# --------------------------------------------------------------------------------------------- builders


def make_reset_envs(config: TrainConfig, env: DoorEnv | None = None) -> Callable:
    """``reset_envs(key, task_id) -> EnvState [num_envs]``: fresh training episodes of the task."""
    env = DoorEnv(config.env) if env is None else env

    def reset_envs(key, task_id):
        return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, config.num_envs), task_id)

    return reset_envs


def restart_key(key: jax.Array, attempt) -> jax.Array:
    """The key of a (seed, task)'s ``attempt``-th stall restart (attempt >= 1) from its task key."""
    return jax.random.fold_in(key, 3_000 + attempt)


def split_task_key(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(agent_key, env_key, carry_key)`` of one (seed, task) key."""
    k_agent, k_env, k_carry = jax.random.split(key, 3)
    return k_agent, k_env, k_carry


def make_begin_task(config: TrainConfig, env: DoorEnv | None = None) -> Callable:
    """``begin_task(agent_state, slot, task_id, key) -> TaskCarry``: agent task start, fresh envs of the
    task, a fresh reward normalizer."""
    reset_envs = make_reset_envs(config, env)
    agent = make_agent(config, env)

    def begin_task(agent_state, slot, task_id, key):
        k_agent, k_env, k_carry = split_task_key(key)
        return TaskCarry(agent=agent.begin(agent_state, slot, k_agent, task_id), env_state=reset_envs(k_env, task_id),
                         reward_norm=reward_normalizer_init(config.num_envs), key=k_carry, noise=noise_init(config))

    return begin_task


def make_rollout(config: TrainConfig, env: DoorEnv | None = None) -> Callable:
    """``rollout(carry, actor, critic, task_id) -> (carry, traj)``: ``rollout_steps`` steps of the
    ``num_envs`` envs (``env.auto_reset_step``) with the given actor and critic, as one ``lax.scan``; the
    running reward normalizer and the key advance in ``carry`` (its agent is untouched). ``traj`` is a
    :class:`Transition` with leading ``[rollout_steps, num_envs]`` axes."""
    env = DoorEnv(config.env) if env is None else env
    rho = float(config.noise_correlation)

    def rollout(carry: TaskCarry, actor, critic, task_id):
        def step(c, _):
            env_state, rn, key, noise = c
            key, k_act = jax.random.split(key)
            obs = env_state.obs
            mean, log_std = actor_apply(actor, obs)
            if rho == 0:
                action = gaussian_sample(k_act, mean, log_std)
            else:
                z = jax.random.normal(k_act, mean.shape, mean.dtype)
                start = (env_state.steps == 0)[:, None]
                noise = jnp.where(start, z, rho * noise + math.sqrt(1.0 - rho * rho) * z)
                action = mean + jnp.exp(log_std) * noise
            log_prob = gaussian_log_prob(mean, log_std, action)
            value = critic_apply(critic, obs)
            env_state, final_obs = jax.vmap(env.auto_reset_step, in_axes=(0, 0, None))(env_state, action, task_id)
            done = env_state.done
            rn, reward = reward_normalizer_update(rn, env_state.reward, done > 0, config.gamma,
                                                  config.reward_clip)
            tr = Transition(obs=obs, action=action, log_prob=log_prob, value=value, reward=reward,
                            raw_reward=env_state.reward, done=done, final_obs=final_obs,
                            success=env_state.metrics["success"], nonfinite_resets=env_state.metrics["nonfinite_resets"])
            return (env_state, rn, key, noise), tr

        (env_state, rn, key, noise), traj = jax.lax.scan(
            step, (carry.env_state, carry.reward_norm, carry.key, carry.noise), None, length=config.rollout_steps)
        return carry.replace(env_state=env_state, reward_norm=rn, key=key, noise=noise), traj

    return rollout


def rollout_batch(config: TrainConfig, traj: Transition, critic) -> PPOBatch:
    """The rollout as one flat PPO batch: GAE (every episode end a time-limit truncation, bootstrapped with
    ``critic``'s value of the episode's final observation; ``critic`` is the one the rollout used) and the
    advantages normalized over the whole rollout."""
    next_values = critic_apply(critic, traj.final_obs)
    ended = traj.done > 0
    advantages, returns = compute_gae(traj.reward, traj.value, next_values, ended, ended,
                                      config.gamma, config.gae_lambda)
    advantages = normalize_advantages(advantages)
    flat = lambda x: x.reshape((config.batch_size,) + x.shape[2:])  # noqa: E731
    return PPOBatch(obs=flat(traj.obs), actions=flat(traj.action), old_log_probs=flat(traj.log_prob),
                    old_values=flat(traj.value), advantages=flat(advantages), returns=flat(returns))


def epoch_minibatches(config: TrainConfig, batch: PPOBatch, key: jax.Array) -> tuple[jax.Array, PPOBatch]:
    """``(next key, minibatches)``: one epoch's permutation of ``batch`` drawn from ``key``, cut into
    ``[minibatches, batch_size / minibatches, ...]``."""
    n_mb = config.minibatches
    mb_size = config.batch_size // n_mb
    key, k_perm = jax.random.split(key)
    perm = permutation(k_perm, config.batch_size)  # jax.random.permutation's numbers, faster on CPU
    return key, jax.tree_util.tree_map(lambda x: x[perm].reshape((n_mb, mb_size) + x.shape[1:]), batch)


def make_learn(config: TrainConfig, agent: Agent | None = None) -> Callable:
    """``learn(agent_state, traj, critic, key) -> (agent_state, metrics)``: the update on one rollout.

    :func:`rollout_batch`, then ``epochs`` x ``minibatches`` steps of the agent's update, each epoch on
    :func:`epoch_minibatches` of a key split from ``key``. Metrics: the minibatch steps' means (``loss``,
    ``policy_loss``, ``value_loss``, ``entropy``, ``approx_kl``, ``grad_norm``) and ``nonfinite_updates``
    (skipped steps). ``agent``: the method's (:func:`make_agent`) unless given.
    """
    agent = make_agent(config) if agent is None else agent

    def learn(agent_state, traj: Transition, critic, key):
        batch = rollout_batch(config, traj, critic)

        def epoch(c, _):
            working, key = c
            key, mbs = epoch_minibatches(config, batch, key)
            working, m = jax.lax.scan(agent.update, working, mbs)
            return (working, key), m

        (working, _), m = jax.lax.scan(epoch, (agent.open(agent_state), key), None, length=config.epochs)
        agent_state = agent.close(working)
        metrics = {k: jnp.mean(m[k]) for k in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl",
                                               "grad_norm")}
        metrics["nonfinite_updates"] = jnp.sum(m["nonfinite"])
        return agent_state, metrics

    return learn


def rollout_metrics(traj: Transition) -> dict:
    """A rollout's figures: diverged-physics resets, mean raw reward, finished episodes and their success
    rate."""
    episodes = jnp.sum(traj.done)
    return {
        "nonfinite_resets": jnp.sum(traj.nonfinite_resets),
        "reward": jnp.mean(traj.raw_reward),
        "episodes": episodes,
        "train_success": jnp.sum(traj.success * traj.done) / jnp.maximum(episodes, 1.0),
    }


def make_update(config: TrainConfig, env: DoorEnv | None = None) -> Callable:
    """``update(carry, slot, task_id) -> (carry, metrics)``: one PPO update, the slot's actor and critic
    (:func:`make_agent`'s ``params``) through :func:`make_rollout`, then :func:`make_learn` with a key split
    from the carry's; metrics: ``learn``'s and :func:`rollout_metrics`."""
    agent = make_agent(config, env)
    rollout = make_rollout(config, env)
    learn = make_learn(config)

    def update(carry: TaskCarry, slot, task_id):
        actor, critic = agent.params(carry.agent, slot)
        carry, traj = rollout(carry, actor, critic, task_id)
        key, k_learn = jax.random.split(carry.key)
        agent_state, metrics = learn(carry.agent, traj, critic, k_learn)
        return carry.replace(agent=agent_state, key=key), {**metrics, **rollout_metrics(traj)}

    return update


def make_train_chunk(config: TrainConfig, env: DoorEnv | None = None) -> Callable:
    """``train_chunk(carry, slot, task_id) -> (carry, metrics)``: ``eval_every`` PPO updates
    (:func:`make_update`) as one ``lax.scan``; metrics are arrays with a leading ``[eval_every]`` axis."""
    update = make_update(config, env)

    def train_chunk(carry: TaskCarry, slot, task_id):
        return jax.lax.scan(lambda c, _: update(c, slot, task_id), carry, None, length=config.eval_every)

    return train_chunk


def make_train_task(config: TrainConfig, num_updates: int | None = None, env: DoorEnv | None = None) -> Callable:
    """``train_task(agent_state, task_id, key, slot=task_id) -> (agent_state, metrics)``, pure.

    The whole task is one ``lax.scan`` over ``num_updates // eval_every`` periods of ``eval_every`` updates,
    each followed by a deterministic evaluation on the held-out worlds. ``num_updates`` is static (default:
    the largest budget in ``config.updates_per_task``; one program per distinct budget). ``task_id``,
    ``slot`` and the agent state are traced: jit once, reuse for every task, vmap over seeds
    (``jax.vmap(train_task, in_axes=(0, None, 0))``). Metrics: ``train`` ``[periods, eval_every]`` arrays,
    ``eval`` ``[periods]`` arrays (success rate, ...).
    """
    env = DoorEnv(config.env) if env is None else env
    num_updates = max(config.updates_per_task) if num_updates is None else int(num_updates)
    if num_updates < config.eval_every or num_updates % config.eval_every:
        raise ValueError(f"num_updates={num_updates} must be a positive multiple of eval_every={config.eval_every}")
    begin = make_begin_task(config, env)
    chunk = make_train_chunk(config, env)
    agent = make_agent(config, env)
    evaluate = evaluate_lib.make_evaluate(config.env, config.eval_worlds, config.eval_seed, env)

    def train_task(agent_state, task_id, key, slot=None):
        slot = task_id if slot is None else slot
        carry = begin(agent_state, slot, task_id, key)

        def period(c, _):
            c, train_metrics = chunk(c, slot, task_id)
            actor, _ = agent.params(c.agent, slot)
            return c, (train_metrics, evaluate(actor, task_id))

        carry, (train_metrics, eval_metrics) = jax.lax.scan(period, carry, None,
                                                            length=num_updates // config.eval_every)
        return carry.agent, {"train": train_metrics, "eval": eval_metrics}

    return train_task
