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
from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_head_session, make_update_step, start_task, task_params
from hnppo_jax.networks import actor_apply, critic_apply, gaussian_log_prob, gaussian_sample
from hnppo_jax.ppo import (PPOBatch, RewardNormalizerState, compute_gae, normalize_advantages,
                           reward_normalizer_init, reward_normalizer_update)
from hnppo_jax.ppo_agent import (PPOAgentConfig, make_ppo_update_step, ppo_agent_init,
                                 ppo_agent_reset_optimizer)

METHODS = ("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc")
HN_METHODS = ("hnppo-fresh", "hnppo", "hnppo-fc")
FRESH_PER_TASK = ("ppo", "hnppo-fresh")  # a new agent at every task


# TrainConfig fields that only schedule chunks on the host (which task, when to restart or end it).
RESTART_SOURCES = ("previous", "earlier", "reset-then-earlier")
RESTART_CHECKS = ("last", "window-best")
SCHEDULE_FIELDS = ("restart_every", "restart_below", "restart_check", "restart_start", "restart_source",
                   "end_task_at", "carry_budget")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One study's hyperparameters (defaults: the paper's budgets, see experiments/presets.py).

    ``updates_per_task[t]`` is the number of PPO updates on task id ``t`` (each ``num_envs * rollout_steps``
    policy steps) and must be a multiple of ``eval_every`` (the learning-curve period, also the host-side
    chunk). ``ppo`` holds the plain-PPO baselines' settings, ``hnppo`` the HN-PPO ones (its
    ``generated_critic`` is set from the method). ``ppo-finetune`` restarts its Adam state at every task
    (as HN-PPO does), keeping the networks.

    ``noise_correlation`` (rho): the rollout's exploration noise. 0 (the reference) draws each step's
    standard-normal noise independently. rho > 0 makes each env's noise an AR(1) process within an episode,
    ``eps_t = rho eps_(t-1) + sqrt(1 - rho^2) z_t`` (a fresh draw at each episode start): still N(0, 1) at
    every step, so the PPO ratio keeps the policy's Gaussian log-prob, but the motion it explores is held for
    about (1 + rho) / (1 - rho) steps. Temporally correlated action noise (Ornstein-Uhlenbeck in DDPG,
    Lillicrap et al. 2016; coloured noise, Eberhard et al. ICLR 2023; gSDE in PPO, Raffin et al. CoRL 2021)
    is the usual answer to tasks that need one direction sustained, as the lever doors do.

    ``restart_every`` (chunks; 0: off, the reference) and ``restart_below``: the stall restart, a named
    extension. After every ``restart_every``-th chunk of a task but the last, each seed whose training
    success over that chunk is below ``restart_below`` begins the task again from the state it started the
    task with (the method's own task start, drawn with a new key: a new embedding or fresh agent, new envs),
    and the task's budget goes on counting. Why: a lever door is found by a seed or never (every method's
    success curve jumps from 0 to ~1 within 0.4M steps, at a time spread over the whole budget), and on the
    push doors an attempt that has not found it by mid-task finds it less often later than a new attempt
    does (``python -m experiments.discovery``). On the pull doors that rate is flat, and the restart study
    found them in none of 18 attempts (README, "When the lever doors are found"): it stays off in the
    presets. The decision reads only the training rollouts (never the held-out evaluation).
    ``restart_start`` (HN methods; None: the study's own ``hnppo.task_start``): the task start a restarted
    attempt begins with. Why: the start that keeps the previous network's motion finds a door that opens
    the same way (a lever-pull door after the pull doors: 6 of 9 seeds, 5 by chunk 3, in the three
    previous-start studies) and mostly misses one that opens the other way (the push doors after them: 2 of
    16 attempts that did not transfer),
    while the output-layer reset does the opposite (3 of 9 on the first lever-pull door, none by chunk 3;
    the push doors in most seeds). Beginning with one and restarting a stalled attempt with the other needs
    no knowledge of which way the door opens.
    ``restart_source`` (HN methods, with a restart start other than ``drawn``): the network a restarted
    attempt starts from. ``previous`` (the default): the previous task's, as the first attempt.
    ``earlier``: restart K of the task at position p starts from the task at position
    ``(p - 1 - K) mod p``, so the restarts go back through every earlier task's network in turn. Why: the
    start network, not the rollout noise, decides a lever-pull door: from one seed's task-1 network four
    key draws all missed the first lever-pull door (the other two seeds found it in all four), and from
    the same seed's task-0 network it was found in chunks 4-6 in all three draws measured
    (docs/runs/probe-attempts). In the tasks 0-3 study with it (docs/runs/hnppo-earlier-0-3-3s) that seed
    opened the lever-pull pair on its third restart, the second from task 0, and every task reached 0.9 in
    every seed (A 0.981); a window of 6 chunks is at the edge of the 4-6 such a restart needs.
    ``reset-then-earlier`` (with a ``restart_start`` other than the study's task start): restart 1 begins
    with ``restart_start`` at the previous network, restart K >= 2 with the study's own task start at
    position ``(p - K) mod p``'s network. Why: the two measured fixes need opposite first restarts. A push
    door after the pull doors is found after an output reset of the previous network (the combined study,
    docs/runs/hnppo-combined-0-5-3s: both stalled seeds on task 4 passed 0.9 within 1.4M steps of restart
    1), and gets a budget of about two restarts; a lever-pull miss is fixed by an older network kept (the
    earlier study), and its task gets the largest budget. So the reset goes first and the earlier networks,
    kept, follow in turn. (K counts restart windows, as the restart's keys do: a seed that first stalls in
    window 2 begins with the earlier network, not the reset.)
    ``restart_check``: what the stall check reads. ``last`` (the default): the training success of the
    window's last chunk. ``window-best``: the best chunk of the window (the ``restart_every`` chunks since
    the last check; a seed restarts only where every one of them is below ``restart_below``). Why: a seed
    that has begun to find a door does not succeed in every chunk. In docs/runs/hnppo-fc-sched-0-5-3s seed
    31415's reset attempt on task 4 reached 0.021 and 0.040 in chunks 10-11, then 0.001 in chunk 12, the
    one chunk ``last`` reads, and was restarted into four pull-door networks that never found the door.

    ``end_task_at`` (None: off, the reference) and ``carry_budget``: the task's budget as a cap, a named
    extension. A task ends after the first chunk in which every seed's training success is at least
    ``end_task_at`` (the seeds move through the tasks together, so one seed still searching keeps the task
    going for all); with ``carry_budget`` the chunks it left unspent are added to the next task's budget,
    so the study never runs more policy steps per seed than ``updates_per_task`` sums to. Why: the doors
    differ by 10x in what they need (task 1 is learned in 0.2M steps after task 0, the lever-pull doors
    are found at a flat, low rate over the whole budget: ``python -m experiments.discovery``), so a
    fixed budget per task spends most of a study where nothing is left to learn. Like the restart, the
    decision reads only the training rollouts.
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
    restart_every: int = 0
    restart_below: float = 0.01
    restart_check: str = "last"
    restart_start: str | None = None
    restart_source: str = "previous"
    end_task_at: float | None = None
    carry_budget: bool = False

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
        if isinstance(self.restart_every, bool) or not isinstance(self.restart_every, int) or self.restart_every < 0:
            raise ValueError(f"restart_every must be an int >= 0 (chunks; 0: no stall restart), got {self.restart_every!r}")
        if isinstance(self.restart_below, bool) or not (
                isinstance(self.restart_below, (int, float)) and 0.0 <= self.restart_below <= 1.0):
            raise ValueError(f"restart_below must be a training success rate in [0, 1], got {self.restart_below!r}")
        if self.restart_check not in RESTART_CHECKS:
            raise ValueError(f"restart_check must be one of {RESTART_CHECKS}, got {self.restart_check!r}")
        if self.restart_check != "last" and not self.restart_every:
            raise ValueError("restart_check is what the stall restart reads: set restart_every too")
        if self.end_task_at is not None and (isinstance(self.end_task_at, bool) or not (
                isinstance(self.end_task_at, (int, float)) and 0.0 < self.end_task_at <= 1.0)):
            raise ValueError(f"end_task_at must be a training success rate in (0, 1] or None (off), "
                             f"got {self.end_task_at!r}")
        if not isinstance(self.carry_budget, bool):
            raise ValueError(f"carry_budget must be a bool, got {self.carry_budget!r}")
        if self.carry_budget and self.end_task_at is None:
            raise ValueError("carry_budget passes on the chunks a task leaves unspent, and only end_task_at "
                             "ends a task early: set end_task_at too")
        if self.restart_start is not None:
            from hnppo_jax.hnppo import TASK_STARTS

            if self.restart_start not in TASK_STARTS:
                raise ValueError(f"restart_start must be one of {TASK_STARTS} or None, got {self.restart_start!r}")
            if not self.is_hn or self.method == "hnppo-fresh":
                raise ValueError(f"restart_start chooses an HN-PPO task start; {self.method} has none to choose")
            if not self.restart_every:
                raise ValueError("restart_start is the start of a stall restart: set restart_every too")
            dataclasses.replace(self.hnppo, task_start=self.restart_start)  # HNPPOConfig's own checks of the pair
        if self.restart_source not in RESTART_SOURCES:
            raise ValueError(f"restart_source must be one of {RESTART_SOURCES}, got {self.restart_source!r}")
        if self.restart_source != "previous":
            if not self.is_hn or self.method == "hnppo-fresh":
                raise ValueError(f"restart_source picks an earlier task's network; {self.method} starts from none")
            if not self.restart_every:
                raise ValueError("restart_source is where a stall restart starts: set restart_every too")
            if self.restart_task_start == "drawn":
                raise ValueError("restart_source needs a restart start that begins at an earlier network "
                                 "(previous, previous-output-reset, ...), not 'drawn'")
            if self.restart_source == "reset-then-earlier":
                if self.restart_task_start == self.hnppo.task_start:
                    raise ValueError("restart_source='reset-then-earlier' alternates two starts: set a "
                                     f"restart_start other than the task start {self.hnppo.task_start!r}")
                if self.hnppo.task_start == "drawn":
                    raise ValueError("restart_source='reset-then-earlier' begins later restarts with the task "
                                     "start at an earlier network: the task start cannot be 'drawn'")
        if not self.reward_clip > 0:
            raise ValueError(f"reward_clip must be > 0, got {self.reward_clip}")
        if self.is_hn and self.hnppo.max_tasks < NUM_TASKS:
            raise ValueError(f"hnppo.max_tasks must be >= {NUM_TASKS}")
        if self.method == "hnppo-fresh" and self.hnppo.task_start == "transfer-gated":
            raise ValueError("hnppo-fresh starts a new agent at every task: there is no previous network for "
                             "task_start='transfer-gated' to keep")
        if self.method == "hnppo-fresh" and self.hnppo.critic_start == "reset":
            raise ValueError("hnppo-fresh starts a new agent (and critic) at every task: critic_start='reset' "
                             "has nothing to reset")
        want_generated = self.method != "hnppo-fc"
        if self.is_hn and self.hnppo.generated_critic != want_generated:
            object.__setattr__(self, "hnppo", dataclasses.replace(self.hnppo, generated_critic=want_generated))

    @property
    def restart_task_start(self) -> str:
        """The HN-PPO task start a stall restart begins with (``restart_start``, else the study's own)."""
        return self.restart_start or self.hnppo.task_start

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
        return dataclasses.replace(
            self.without_schedule(), method=kind, updates_per_task=(self.eval_every,) * NUM_TASKS, eval_worlds=1,
            eval_seed=0, hnppo=self.hnppo if self.is_hn else HNPPOConfig(),
            ppo=PPOAgentConfig() if self.is_hn else self.ppo)

    def without_schedule(self) -> "TrainConfig":
        """This config with the host-side task scheduling at its defaults (off): the stall restart and the
        early end shape no compiled program."""
        off = {f.name: f.default for f in dataclasses.fields(self) if f.name in SCHEDULE_FIELDS}
        return dataclasses.replace(self, **off)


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


def make_agent(config: TrainConfig, env: DoorEnv | None = None) -> Agent:
    """``env`` is used (built from ``config.env`` when None) only by the transfer-gated HN-PPO start."""
    method = config.method
    if config.is_hn:
        hc = config.hnppo
        gated = hc.task_start == "transfer-gated"  # TrainConfig refuses it for hnppo-fresh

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

    def init(key):
        return ppo_agent_init(key, pc)

    def begin(state, slot, key, task_id, source=None):  # source: HN-PPO's only (TrainConfig refuses it here)
        if method == "ppo":
            return ppo_agent_init(key, pc)
        return ppo_agent_reset_optimizer(state, pc)  # ppo-finetune: keep the networks, restart Adam

    def params(state, slot):
        return state.actor, state.critic

    return Agent(init, begin, params, make_ppo_update_step(pc))


# The host-side schedule's decisions after 1-based ``chunk`` of a task's ``n_chunks`` (none after its last),
# from each seed's training success over that chunk: shared by the study loop and the branch's replay of it.


def ends_task(config: TrainConfig, chunk: int, n_chunks: int, train_success) -> bool:
    """``TrainConfig.end_task_at``: every seed at least the threshold ends the task after this chunk."""
    return (config.end_task_at is not None and chunk < n_chunks
            and all(s >= config.end_task_at for s in train_success))


def stalled_seeds(config: TrainConfig, chunk: int, n_chunks: int, train_success) -> list[bool]:
    """Per seed, whether a stall restart (``TrainConfig.restart_every``) begins it again after this chunk.
    ``train_success[s]`` is seed s's training success per chunk of this task so far (chunks 1..``chunk``);
    ``TrainConfig.restart_check`` says which of the window's chunks the check reads."""
    due = bool(config.restart_every) and chunk % config.restart_every == 0 and chunk < n_chunks
    if not due:
        return [False] * len(train_success)
    for s in train_success:
        if len(s) < chunk:
            raise ValueError(f"stalled_seeds needs every chunk of the task up to chunk {chunk}, got {len(s)}")
    window = chunk - 1 if config.restart_check == "last" else chunk - config.restart_every
    return [max(s[window:chunk]) < config.restart_below for s in train_success]


def restart_attempt(config: TrainConfig, chunk: int) -> int:
    """The number of the stall restart after this chunk (it picks the restart's keys and source)."""
    return chunk // config.restart_every


def carried_chunks(config: TrainConfig, tasks, task_chunks: list[dict]) -> int:
    """What the tasks recorded in ``task_chunks`` left unspent for the next (``TrainConfig.carry_budget``):
    their own budgets less the chunks they ran (a recorded budget already holds what it was passed, so it
    is not the base)."""
    if not config.carry_budget:
        return 0
    return sum(config.chunks(tasks[q]) - tc["run"] for q, tc in enumerate(task_chunks))


def restart_source_slot(config: TrainConfig, position: int, attempt: int) -> int | None:
    """The slot a stall restart ``attempt`` (>= 1) of the task at ``position`` starts from under
    ``config.restart_source`` (None: the task start's own, the previous slot)."""
    return restart_plan(config, position, attempt)[1]


def restart_plan(config: TrainConfig, position: int, attempt: int) -> tuple[str, int | None]:
    """``(task_start, source_slot)`` of stall restart ``attempt`` (>= 1) of the task at ``position``: the
    HN-PPO task start it begins with and the earlier slot whose network that start reads (None: the
    previous slot, as the first attempt), under ``config.restart_source``."""
    if config.restart_source == "previous" or position < 1 or attempt < 1:
        return config.restart_task_start, None
    if config.restart_source == "earlier":
        return config.restart_task_start, (position - 1 - attempt) % position
    if attempt == 1:  # reset-then-earlier
        return config.restart_task_start, None
    return config.hnppo.task_start, (position - attempt) % position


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


def make_learn(config: TrainConfig, agent: Agent | None = None) -> Callable:
    """``learn(agent_state, traj, critic, key) -> (agent_state, metrics)``: the update on one rollout.

    GAE (every episode end a time-limit truncation, bootstrapped with ``critic``'s value of the episode's
    final observation; ``critic`` is the one the rollout used), advantages normalized over the whole rollout,
    then ``epochs`` x ``minibatches`` steps of the agent's update, each epoch on a fresh permutation drawn
    from ``key``. Metrics: the minibatch steps' means (``loss``, ``policy_loss``, ``value_loss``,
    ``entropy``, ``approx_kl``, ``grad_norm``) and ``nonfinite_updates`` (skipped steps). ``agent``: the
    method's (:func:`make_agent`) unless given.
    """
    agent = make_agent(config) if agent is None else agent
    n_mb = config.minibatches
    mb_size = config.batch_size // n_mb

    def learn(agent_state, traj: Transition, critic, key):
        next_values = critic_apply(critic, traj.final_obs)
        ended = traj.done > 0
        advantages, returns = compute_gae(traj.reward, traj.value, next_values, ended, ended,
                                          config.gamma, config.gae_lambda)
        advantages = normalize_advantages(advantages)
        flat = lambda x: x.reshape((config.batch_size,) + x.shape[2:])  # noqa: E731
        batch = PPOBatch(obs=flat(traj.obs), actions=flat(traj.action), old_log_probs=flat(traj.log_prob),
                         old_values=flat(traj.value), advantages=flat(advantages), returns=flat(returns))

        def epoch(c, _):
            working, key = c
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, config.batch_size)
            mbs = jax.tree_util.tree_map(lambda x: x[perm].reshape((n_mb, mb_size) + x.shape[1:]), batch)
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
