"""The HN-PPO agent: state, task start, and the per-minibatch update in the reference order.

Per minibatch (docs/REFERENCE.md, section 3, steps 1-6):
  1. loss and gradient over (theta, current embedding row, fresh critic if used);
  2. clip by ONE joint global norm over all of them (``max_grad_norm``, 1e-4 in the paper);
  3. step the embedding's Adam with its part;
  4. lookahead: dTheta = the step theta's Adam would take on its clipped gradient, state not advanced;
  5. the output regularizer's gradient w.r.t. theta at theta + dTheta, added UNCLIPPED to theta's gradient;
  6. step theta's Adam (and the fresh critic's).

That is ``update_rule="paper"``. ``update_rule="output"`` (:mod:`hnppo_jax.head_step`) steps the generated
network of the current task with PPO's own optimizer and solves that step into the hypernetwork's head so
that the lookahead regularizer is zero (every earlier task's generated network restored to its target).

The task id is traced data (``state.task_id``), embeddings/targets are fixed-size arrays, so one compiled
update serves every task. A non-finite loss/gradient skips the whole step (params and optimizer states
stay as they were) and is counted in the metrics and in ``state.skipped_steps``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from hnppo_jax.guards import tree_select
from hnppo_jax.head_step import augmented_features, head_coefficients, solve_head_step
from hnppo_jax.hypernet import (HNET_INITS, HypernetSpec, actor_mean_mask, check_ppo_solve, chunked_inits,
                                critic_mask, generate_params, hypernet_init, last_hidden, output_layer_mask,
                                ppo_init_flat, record_targets, solve_chunked_head)
from hnppo_jax.networks import NetworkSpec, Params, init_actor, init_critic, unflatten_target
from hnppo_jax.optim import ADAM_FLAVORS, lookahead_step, make_adam
from hnppo_jax.ppo import PPOLossConfig, make_ppo_loss
from hnppo_jax.regularizer import output_regularizer

LossFn = Callable[[Params, Params, Any], tuple[jax.Array, dict]]

HNPPO_LOSS = PPOLossConfig(clip_eps=0.3, vf_coef=0.5, ent_coef=0.01, value_loss="clipped_mse")

UPDATE_RULES = ("paper", "output")
TASK_STARTS = ("drawn", "previous", "previous-output-reset", "previous-shrink-perturb", "transfer-gated",
               "previous-embedding", "embedding-gated", "previous-embedding-head-reset")
# The starts that only choose the new task's embedding (theta unchanged), so that any hypernetwork can take
# them, a chunked one included; the others solve the output layer for the new task.
EMBEDDING_STARTS = ("drawn", "previous-embedding", "embedding-gated", "previous-embedding-head-reset")
# The starts that read the previous network's measured success on the new task (train.make_agent measures it).
GATED_STARTS = ("transfer-gated", "embedding-gated")
# The starts that copy an earlier task's embedding, which only the paper rule trains apart.
COPIED_EMBEDDING_STARTS = ("previous-embedding", "embedding-gated", "previous-embedding-head-reset")
# The starts that need task_heads: they keep the generated trunk and reset the task's own mean layer.
HEAD_RESET_STARTS = ("previous-embedding-head-reset",)
CRITIC_STARTS = ("previous", "reset")


def _check_positive(name: str, value, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"HNPPOConfig.{name} must be {bound}, got {value}")


@dataclasses.dataclass(frozen=True)
class HNPPOConfig:
    """HN-PPO hyperparameters; defaults are the paper's (Table 6 and the run configs).

    ``generated_critic=True`` is HN-PPO (the hypernetwork generates actor and critic); ``False`` is HN-PPO+fc
    (a fresh plain critic per task). ``embedding_lr``/``critic_lr`` default to ``lr``. ``head_lr`` is the
    learning rate of the hypernetwork's output layer only (default ``lr``, the reference: one rate for all
    of theta); with plain Adam a step of a wide hidden layer moves every generated weight many times more
    than the same step of the head, so a separate head rate lets the two move the outputs comparably.
    ``lookahead=False``
    drops step 4 (dTheta = 0), an ablation, not the reference.

    ``hnet_init`` is one of ``hypernet.HNET_INITS`` (``torch``: the reference). ``update_rule="output"``
    (:mod:`hnppo_jax.head_step`) makes ``lr`` / ``adam_flavor`` / ``adam_eps`` / ``max_grad_norm`` the
    generated network's own optimizer (PPO's: clip, then Adam over the generated numbers), solves its step
    into the head with the earlier tasks' outputs held at their targets (``head_ridge``: the solve's
    relative ridge), and keeps the hidden layers and embeddings fixed (``head_lr``/``embedding_lr`` do not
    apply). There beta > 0 holds the earlier tasks exactly (its size only scales the reported ``reg_loss``,
    which the solve drives to ~0), and beta = 0, the paper's regularizer-free ablation, holds none: the
    solve realizes the current task's step alone and the earlier tasks' outputs move with the shared head,
    as they would without the regularizer. Under either rule, a start other than ``drawn`` at beta = 0
    holds none either (``_start_at_previous``; docs/DECISIONS.md, "beta = 0 under the output rule").

    ``task_start``: where a new task's generated network starts. ``drawn`` (the reference): wherever the
    hypernetwork maps the new N(0, 1) embedding. ``previous``: exactly the previous task's generated network
    (as fine-tuning starts), set by one head solve that holds every earlier task at its target.
    ``previous-output-reset``: the same with the actor's output layer (mean weight and bias, log-std) back at
    PPO's init (the last-layer reset of Nikishin et al. 2022). ``previous-shrink-perturb``: the previous
    actor shrunk toward a fresh PPO init, ``start_keep * previous + (1 - start_keep) * init``, a new draw per
    task (Ash & Adams 2020). ``transfer-gated``: per seed, ``previous`` when the previous task's network
    already opens the new task (deterministic success on ``transfer_worlds`` fresh training worlds of it at
    least ``transfer_threshold``), else ``previous-output-reset``; the trainer measures that success and
    passes it to :func:`start_task`, and ``state.start_transfer`` records it (-1 at the first task).
    ``previous-embedding``: the new task's embedding is a copy of the previous task's, theta unchanged, so
    the new task generates exactly the previous task's network; unlike ``previous`` it solves nothing, so a
    chunked hypernetwork can take it, and it needs the paper rule (the embeddings train apart; the output
    rule keeps them fixed, and two tasks on one embedding cannot be held apart). ``embedding-gated``: per
    seed, ``previous-embedding`` when the previous network already does the new task (measured as for
    ``transfer-gated``), else ``drawn``: the gate of ``transfer-gated`` for a hypernetwork that starts a task
    by its embedding alone (docs/DECISIONS.md, H13). ``previous-embedding-head-reset`` (``task_heads``
    only): the previous task's embedding, so its generated trunk and critic, with the task's mean layer and
    (``own_log_std``) log std at PPO's init: ``previous-output-reset`` for a hypernetwork that starts a task
    by its embedding alone (docs/DECISIONS.md, H19).
    Why each start: docs/DECISIONS.md, "Task starts".

    ``critic_start`` (the generated critic at a new task, with a task start other than ``drawn``):
    ``previous`` (the default) starts it at the previous task's critic; ``reset`` writes PPO's initial critic
    (orthogonal, gain sqrt(2)) into the new task's slot by the same head solve, the generated counterpart of
    HN-PPO+fc's fresh critic; with ``transfer-gated`` it is reset whichever way the gate goes. Why:
    docs/DECISIONS.md, "The critic reset".

    ``own_log_std`` (paper rule): the current task's policy log std is a trainable vector of its own,
    outside the hypernetwork, set to PPO's init (0: std 1) at every task start and restart and trained by
    the joint clip and an Adam at ``lr``; the generated log std is not used. Evaluation takes the mean
    action, so what a task keeps is unchanged. Why: a chunked network's restarts otherwise explore with the
    std its shared weights learned on earlier tasks (docs/DECISIONS.md, H11).

    ``task_heads`` (paper rule): each task's actor mean layer is its own, stored per task (a multi-head
    network whose trunk the hypernetwork generates): at PPO's init (orthogonal, gain 0.01) at the task's
    start and every restart, trained by the joint clip and an Adam at ``lr``, and read by that task's policy
    ever after; the generated mean layer is not used, so the regularizer leaves it out. A start that begins
    at an earlier task's whole network (``previous``, ``previous-embedding``, a gate that keeps) copies that
    task's head too, and with ``own_log_std`` keeps the log std the state acts with, so the new task acts
    exactly as the network it starts from (docs/DECISIONS.md, H16). Why the heads: the compact
    network's drawn attempts at a push door start with the x-slide mean saturated past the action box, as
    the dense network's did before its output reset (docs/DECISIONS.md, H15).
    """

    network: NetworkSpec = NetworkSpec()
    generated_critic: bool = True
    embedding_dim: int = 8
    hypernet_hidden: tuple[int, ...] = (640, 640)
    chunk_size: int = 0  # > 0: a chunked hypernetwork (hypernet.ChunkedHyperNetwork; paper rule, torch init)
    chunk_embedding_dim: int = 8
    base_vector: bool = False  # a chunked hypernetwork's base vector (hypernet.HypernetSpec.base_vector)
    max_tasks: int = 6
    lr: float = 0.005
    embedding_lr: float | None = None
    critic_lr: float | None = None
    head_lr: float | None = None
    head_bias_lr: float | None = None
    hidden_lr: float | None = None
    adam_eps: float = 1e-5
    adam_flavor: str = "torch"
    beta: float = 0.001
    max_grad_norm: float = 1e-4
    lookahead: bool = True
    loss: PPOLossConfig = HNPPO_LOSS
    hnet_init: str = "torch"
    update_rule: str = "paper"
    head_ridge: float = 1e-6
    task_start: str = "drawn"
    critic_start: str = "previous"
    transfer_threshold: float = 0.5
    transfer_worlds: int = 32
    start_keep: float = 0.5
    own_log_std: bool = False
    task_heads: bool = False

    def __post_init__(self):
        if not isinstance(self.network, NetworkSpec):
            raise ValueError(f"HNPPOConfig.network must be a NetworkSpec, got {type(self.network).__name__}")
        if not isinstance(self.max_tasks, int) or self.max_tasks < 1:
            raise ValueError(f"HNPPOConfig.max_tasks must be a positive int, got {self.max_tasks!r}")
        _check_positive("lr", self.lr)
        if self.embedding_lr is not None:
            _check_positive("embedding_lr", self.embedding_lr)
        if self.critic_lr is not None:
            _check_positive("critic_lr", self.critic_lr)
        for name in ("head_lr", "head_bias_lr", "hidden_lr"):
            if getattr(self, name) is not None:
                _check_positive(name, getattr(self, name))
        _check_positive("adam_eps", self.adam_eps, allow_zero=True)
        _check_positive("beta", self.beta, allow_zero=True)
        _check_positive("max_grad_norm", self.max_grad_norm)
        if self.adam_flavor not in ADAM_FLAVORS:
            raise ValueError(f"HNPPOConfig.adam_flavor must be one of {ADAM_FLAVORS}, got {self.adam_flavor!r}")
        if not isinstance(self.loss, PPOLossConfig):
            raise ValueError(f"HNPPOConfig.loss must be a PPOLossConfig, got {type(self.loss).__name__}")
        if self.hnet_init not in HNET_INITS:
            raise ValueError(f"HNPPOConfig.hnet_init must be one of {HNET_INITS}, got {self.hnet_init!r}")
        if self.update_rule not in UPDATE_RULES:
            raise ValueError(f"HNPPOConfig.update_rule must be one of {UPDATE_RULES}, got {self.update_rule!r}")
        _check_positive("head_ridge", self.head_ridge)
        if self.task_start not in TASK_STARTS:
            raise ValueError(f"HNPPOConfig.task_start must be one of {TASK_STARTS}, got {self.task_start!r}")
        if self.critic_start not in CRITIC_STARTS:
            raise ValueError(f"HNPPOConfig.critic_start must be one of {CRITIC_STARTS}, got {self.critic_start!r}")
        if self.critic_start == "reset" and not self.generated_critic:
            raise ValueError("HNPPOConfig.critic_start='reset' resets the generated critic; without one "
                             "(HN-PPO+fc) the critic is fresh at every task already")
        if self.critic_start == "reset" and self.task_start in EMBEDDING_STARTS:
            raise ValueError("HNPPOConfig.critic_start='reset' needs a task start that writes the new task's "
                             f"network (previous, previous-output-reset, transfer-gated), not {self.task_start!r}")
        if isinstance(self.transfer_threshold, bool) or not (
                isinstance(self.transfer_threshold, (int, float)) and 0.0 <= self.transfer_threshold <= 1.0):
            raise ValueError(f"HNPPOConfig.transfer_threshold must be a success rate in [0, 1], "
                             f"got {self.transfer_threshold!r}")
        if isinstance(self.transfer_worlds, bool) or not isinstance(self.transfer_worlds, int) or self.transfer_worlds < 1:
            raise ValueError(f"HNPPOConfig.transfer_worlds must be a positive int, got {self.transfer_worlds!r}")
        if isinstance(self.start_keep, bool) or not (
                isinstance(self.start_keep, (int, float)) and 0.0 < self.start_keep < 1.0):
            raise ValueError(f"HNPPOConfig.start_keep (the previous network's share in the shrink-and-perturb "
                             f"start) must be in (0, 1), got {self.start_keep!r}")
        if not isinstance(self.own_log_std, bool):
            raise ValueError(f"HNPPOConfig.own_log_std must be a bool, got {self.own_log_std!r}")
        if self.own_log_std and self.update_rule != "paper":
            raise ValueError("HNPPOConfig.own_log_std needs update_rule='paper' (the output rule's step is solved "
                             "into the generated network, log std included)")
        if not isinstance(self.task_heads, bool):
            raise ValueError(f"HNPPOConfig.task_heads must be a bool, got {self.task_heads!r}")
        if self.task_heads and self.update_rule != "paper":
            raise ValueError("HNPPOConfig.task_heads needs update_rule='paper' (the output rule's step is solved "
                             "into the generated output layer)")
        group_rates = (self.head_lr, self.head_bias_lr, self.hidden_lr, self.embedding_lr)
        if self.update_rule == "output" and any(v is not None for v in group_rates):
            raise ValueError("HNPPOConfig: head_lr/head_bias_lr/hidden_lr/embedding_lr do not apply with "
                             "update_rule='output' (the head is solved, hidden layers and embeddings stay fixed)")
        object.__setattr__(self, "hypernet_hidden", tuple(self.hypernet_hidden))
        spec = self.hypernet_spec  # building it validates the sizes (HypernetSpec's checks)
        if spec.chunked and self.update_rule == "output":
            raise ValueError("HNPPOConfig: the output rule solves for one feature vector per task; a chunked "
                             "hypernetwork has one per chunk: use update_rule='paper'")
        if spec.chunked and self.hnet_init not in chunked_inits(spec):
            raise ValueError(f"HNPPOConfig: a chunked hypernetwork takes hnet_init='torch' or 'ppo-solve' ('bias' "
                             f"with base_vector), not {self.hnet_init!r}")
        if self.hnet_init == "ppo-solve":
            check_ppo_solve(spec)
        if spec.chunked and self.task_start not in EMBEDDING_STARTS:
            raise ValueError(f"HNPPOConfig: a chunked hypernetwork starts a task at an embedding ({EMBEDDING_STARTS}; "
                             f"the other starts solve the output layer for one task), not {self.task_start!r}")
        if self.task_start in HEAD_RESET_STARTS and not self.task_heads:
            raise ValueError(f"HNPPOConfig: task_start={self.task_start!r} resets the task's own mean layer: "
                             "it needs task_heads=True (a generated mean layer cannot be reset on its own)")
        if self.task_start in COPIED_EMBEDDING_STARTS and self.update_rule != "paper":
            raise ValueError(f"HNPPOConfig: task_start={self.task_start!r} gives the new task the previous task's "
                             "embedding; the output rule never trains embeddings, so the two would stay one: "
                             "use update_rule='paper'")

    @property
    def hypernet_spec(self) -> HypernetSpec:
        return HypernetSpec(target=self.network, generated_critic=self.generated_critic,
                            embedding_dim=self.embedding_dim, hidden=self.hypernet_hidden,
                            chunk_size=self.chunk_size, chunk_embedding_dim=self.chunk_embedding_dim,
                            base_vector=self.base_vector)


@struct.dataclass
class HNPPOState:
    theta: Params                      # hypernetwork weights (embeddings excluded)
    embeddings: jax.Array              # [max_tasks, embedding_dim]
    embedding_initialized: jax.Array   # [max_tasks] bool: slot drawn at some task start
    targets: jax.Array                 # [max_tasks, n_outputs], h(e_t, theta) recorded at task start
    target_mask: jax.Array             # [max_tasks] bool, t < task_id
    task_id: jax.Array                 # int32 scalar, the current task
    critic: Params | None              # fresh critic (HN-PPO+fc) or None
    theta_opt_state: Any               # over theta ("paper"), or over the generated vector ("output")
    embedding_opt_state: Any           # Adam state of the current embedding row only
    critic_opt_state: Any
    skipped_steps: jax.Array           # int32, non-finite steps skipped since init
    # a gated task start (GATED_STARTS): the previous network's success on this task at its start (-1: none
    # measured); None otherwise, so that the other starts' states (and checkpoints) keep their structure.
    start_transfer: jax.Array | None = None
    # own_log_std: the current task's log std and its Adam state; None otherwise (the same structure rule).
    log_std: jax.Array | None = None
    log_std_opt_state: Any = None
    # task_heads: every task's stored actor mean layer {"weight": [max_tasks, act, hidden], "bias": [max_tasks,
    # act]} and the current row's Adam state; None otherwise (the same structure rule).
    heads: Params | None = None
    head_opt_state: Any = None


@dataclasses.dataclass(frozen=True)
class HNPPOOptimizers:
    theta: optax.GradientTransformation
    embedding: optax.GradientTransformation
    critic: optax.GradientTransformation
    log_std: optax.GradientTransformation
    head: optax.GradientTransformation


def make_optimizers(config: HNPPOConfig) -> HNPPOOptimizers:
    """Three separate Adams (the reference keeps one per parameter group; all restart every task).

    Under ``update_rule="output"`` the ``theta`` optimizer is the generated network's own Adam: its state
    lives over the flat generated vector of the current task, not over theta.
    """
    adam = lambda lr: make_adam(lr, eps=config.adam_eps, flavor=config.adam_flavor)
    theta_opt = adam(config.lr)
    if any(v is not None for v in (config.head_lr, config.head_bias_lr, config.hidden_lr)):
        pick = lambda v, d: d if v is None else v
        head_lr = pick(config.head_lr, config.lr)
        rates = {"hidden": pick(config.hidden_lr, config.lr), "head_kernel": head_lr,
                 "head_bias": pick(config.head_bias_lr, head_lr)}
        # Labels by the hypernetwork's layer names (hypernet.HyperNetwork: hidden_<i>, head).
        labels = lambda theta: {name: ({"kernel": "head_kernel", "bias": "head_bias"} if name == "head" else
                                       jax.tree_util.tree_map(lambda _: "hidden", sub))
                                for name, sub in theta.items()}
        theta_opt = optax.multi_transform({k: adam(v) for k, v in rates.items()}, labels)
    return HNPPOOptimizers(
        theta=theta_opt,
        embedding=adam(config.lr if config.embedding_lr is None else config.embedding_lr),
        critic=adam(config.lr if config.critic_lr is None else config.critic_lr),
        log_std=adam(config.lr), head=adam(config.lr))


def _fresh_log_std(opts: HNPPOOptimizers, config: HNPPOConfig, current: jax.Array | None = None,
                   from_source: jax.Array | bool = False) -> dict:
    """Under ``own_log_std``: PPO's initial log std (0) with a new Adam state; None fields otherwise. With
    ``task_heads``, a start that begins at an earlier network (``from_source``) keeps ``current``, the log
    std the state acts with (the last trained task's: exact for a start at the previous slot), so that the
    copy acts as the network it starts from."""
    if not config.own_log_std:
        return {"log_std": None, "log_std_opt_state": None}
    log_std = jnp.zeros((config.network.action_dim,), jnp.float32)
    if config.task_heads and current is not None:
        log_std = jnp.where(from_source, current, log_std)
    return {"log_std": log_std, "log_std_opt_state": opts.log_std.init(log_std)}


def _task_head(heads: Params, task_id: jax.Array | int) -> Params:
    return jax.tree_util.tree_map(lambda a: a[task_id], heads)


def _set_task_head(heads: Params, task_id: jax.Array, row: Params) -> Params:
    return jax.tree_util.tree_map(lambda a, r: a.at[task_id].set(r), heads, row)


def _acting_actor(generated: Params, log_std: jax.Array | None, head: Params | None) -> Params:
    """The actor that acts: the generated one, with the task's own log std and mean layer where they exist."""
    actor = generated if log_std is None else {**generated, "log_std": log_std}
    return actor if head is None else {**actor, "mean": head}


def _fresh_heads(opts: HNPPOOptimizers, config: HNPPOConfig, heads: Params | None, task_id: jax.Array,
                 initialized: jax.Array, key: jax.Array, source_slot: jax.Array | None = None,
                 from_source: jax.Array | bool = False) -> dict:
    """Under ``task_heads``: task ``task_id``'s mean layer with a new Adam state; None fields otherwise.
    The row is kept where the slot already holds the task (as its embedding is); else, where the start
    begins at the whole network of ``source_slot`` (``from_source``), that slot's head (under
    ``previous-shrink-perturb`` moved toward PPO's init by ``start_keep``, as the generated actor is), so
    that the new task acts exactly as the network it starts from; else PPO's init."""
    if not config.task_heads:
        return {"heads": None, "head_opt_state": None}
    init = init_actor(key, config.network)["mean"]
    if heads is None:
        heads = jax.tree_util.tree_map(lambda a: jnp.zeros((config.max_tasks,) + a.shape, a.dtype), init)
    start = init
    if source_slot is not None:
        keep = config.start_keep if config.task_start == "previous-shrink-perturb" else 1.0
        copied = jax.tree_util.tree_map(lambda src, new: keep * src + (1.0 - keep) * new,
                                        _task_head(heads, source_slot), init)
        start = jax.tree_util.tree_map(lambda c, new: jnp.where(from_source, c, new), copied, init)
    row = jax.tree_util.tree_map(lambda new, old: jnp.where(initialized, old, new), start, _task_head(heads, task_id))
    return {"heads": _set_task_head(heads, task_id, row), "head_opt_state": opts.head.init(row)}


def _penalized_entries(config: HNPPOConfig) -> jax.Array | None:
    """The generated numbers the regularizer holds: all of them, or under ``task_heads`` all but the actor's
    mean layer (no policy reads it)."""
    if not config.task_heads:
        return None
    return ~actor_mean_mask(config.hypernet_spec)


def paced_rates(theta: Params, pace: float, spec: HypernetSpec, key: jax.Array | None = None,
                n_probe: int = 256) -> dict:
    """Per-group Adam rates under the paper's rule such that one step moves the generated numbers by about
    ``pace`` (PPO's lr: how far PPO's Adam moves each of its own weights in a step).

    Under Adam every entry moves by about its rate per step, so a step of the head moves each generated
    number by ``head_bias_lr + head_lr * ||h||_1`` (h: the last hidden features, >= 0 after ReLU; the
    kernel's per-entry steps all share the sign of the output's gradient). Half the pace goes to each:
    ``head_bias_lr = pace / 2``, ``head_lr = pace / (2 E||h||_1)`` over N(0, 1) embeddings. A hidden-layer
    step moves every generated number together along at most ``hidden[-1]`` directions (docs/REFERENCE.md, section 7), so
    it gets ``pace * 1e-4``; the embedding ``pace / 10`` (the probe of docs/REFERENCE.md section 7: 1e-7 and 1e-4 at pace 1e-3).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    h = last_hidden(theta, jax.random.normal(key, (n_probe, spec.embedding_dim), jnp.float32))
    h_l1 = float(jnp.mean(jnp.sum(jnp.abs(h), axis=-1)))
    return {"head_bias_lr": pace / 2.0, "head_lr": pace / (2.0 * max(h_l1, 1e-12)), "hidden_lr": pace * 1e-4,
            "embedding_lr": pace / 10.0}


def hnppo_init(key: jax.Array, config: HNPPOConfig) -> HNPPOState:
    """Fresh agent before any task: theta drawn (PyTorch-default init), no embedding drawn yet.

    Call :func:`start_task` before training a task.
    """
    spec = config.hypernet_spec
    theta_key, critic_key = jax.random.split(key)
    theta = hypernet_init(theta_key, spec, config.hnet_init)
    opts = make_optimizers(config)
    embeddings = jnp.zeros((config.max_tasks, config.embedding_dim), jnp.float32)
    critic = None if config.generated_critic else init_critic(critic_key, config.network)
    return HNPPOState(
        theta=theta,
        embeddings=embeddings,
        embedding_initialized=jnp.zeros((config.max_tasks,), bool),
        targets=jnp.zeros((config.max_tasks, spec.n_outputs), jnp.float32),
        target_mask=jnp.zeros((config.max_tasks,), bool),
        task_id=jnp.zeros((), jnp.int32),
        critic=critic,
        theta_opt_state=_theta_opt_init(opts, theta, config),
        embedding_opt_state=opts.embedding.init(embeddings[0]),
        critic_opt_state=None if critic is None else opts.critic.init(critic),
        skipped_steps=jnp.zeros((), jnp.int32),
        start_transfer=jnp.full((), -1.0, jnp.float32) if config.task_start in GATED_STARTS else None,
        **_fresh_log_std(opts, config),
        **_fresh_heads(opts, config, None, jnp.zeros((), jnp.int32), jnp.ones((), bool), critic_key))


def _theta_opt_init(opts: HNPPOOptimizers, theta: Params, config: HNPPOConfig) -> Any:
    if config.update_rule == "output":
        return opts.theta.init(jnp.zeros((config.hypernet_spec.n_outputs,), jnp.float32))
    return opts.theta.init(theta)


def start_task(state: HNPPOState, task_id: jax.Array | int, key: jax.Array, config: HNPPOConfig,
               transfer: jax.Array | float | None = None, source: jax.Array | int | None = None) -> HNPPOState:
    """Begin task ``task_id`` (traced or concrete int).

    Draws that task's embedding N(0, 1) unless the slot already holds one (e.g. revisiting a task), records
    the targets h(e_t, theta) for every t < task_id, restarts all optimizer states and re-initializes the
    fresh critic (orthogonal, gain sqrt(2)). ``transfer`` (a gated start only, required there): the
    previous task's network's success on this task (traced scalar); at least ``config.transfer_threshold``
    keeps that network (``embedding-gated``: its embedding), below it resets its output layer
    (``embedding-gated``: draws the embedding). ``source`` (a task
    start other than ``drawn``; None: ``task_id - 1``): the earlier task whose recorded network the new task
    starts from (the protocol's ``restart_source``, :mod:`hnppo_jax.protocol`).
    """
    if isinstance(task_id, int) and not 0 <= task_id < config.max_tasks:
        raise ValueError(f"start_task: task_id must be in [0, {config.max_tasks}), got {task_id}")
    gated = config.task_start in GATED_STARTS
    if gated and transfer is None:
        raise ValueError(f"start_task: task_start={config.task_start!r} needs the measured transfer "
                         "(train.make_agent measures it)")
    if not gated and transfer is not None:
        raise ValueError(f"start_task: transfer applies only to a gated task start {GATED_STARTS}, "
                         f"not {config.task_start!r}")
    if source is not None and config.task_start == "drawn":
        raise ValueError("start_task: source is the earlier network a start begins at; 'drawn' begins at none")
    if isinstance(source, int) and isinstance(task_id, int) and task_id > 0 and not 0 <= source < task_id:
        raise ValueError(f"start_task: source must be an earlier task in [0, {task_id}), got {source}")
    spec = config.hypernet_spec
    opts = make_optimizers(config)
    task_id = jnp.asarray(task_id, jnp.int32)
    emb_key, critic_key = jax.random.split(key)
    drawn = jax.random.normal(emb_key, (config.embedding_dim,), jnp.float32)
    if gated:
        transfer = jnp.where(task_id > 0, jnp.asarray(transfer, jnp.float32), -1.0)
        kept = transfer >= config.transfer_threshold
    if config.task_start in COPIED_EMBEDDING_STARTS:
        # The draw above is made either way, so that where the gate draws the start equals 'drawn''s.
        copy = kept if config.task_start == "embedding-gated" else task_id > 0
        drawn = jnp.where(copy, state.embeddings[_source_slot(task_id, source)], drawn)
    row = jnp.where(state.embedding_initialized[task_id], state.embeddings[task_id], drawn)
    embeddings = state.embeddings.at[task_id].set(row)
    targets, mask = record_targets(state.theta, embeddings, task_id, spec)
    theta = state.theta
    if config.hnet_init == "ppo-solve":
        # The first task's first start (a restart of it too: its state is the one before the task) generates
        # PPO's initial networks; later tasks start where the protocol says, theta untouched.
        first = (task_id == 0) & ~state.embedding_initialized[0]
        solved = solve_chunked_head(theta, row, ppo_init_flat(jax.random.fold_in(critic_key, 2), spec), spec,
                                    config.head_ridge)
        theta = jax.tree_util.tree_map(lambda new, old: jnp.where(first, new, old), solved, theta)
    # Whether the start begins at the source slot's whole network (its head too, under task_heads).
    from_source = (task_id > 0) & (config.task_start != "drawn")
    if config.task_start in COPIED_EMBEDDING_STARTS:
        from_source = copy
    if config.task_start in HEAD_RESET_STARTS:  # the trunk is the source's, its own layers PPO's init
        from_source = jnp.asarray(False)
    if config.task_start not in EMBEDDING_STARTS:
        if gated:
            reset_output = ~kept
        else:
            reset_output = config.task_start == "previous-output-reset"
        from_source = from_source & ~jnp.asarray(reset_output)
        theta = _start_at_previous(theta, embeddings, targets, task_id, config,
                                   key=jax.random.fold_in(critic_key, 1), reset_output=reset_output, source=source)
    critic = None if config.generated_critic else init_critic(critic_key, config.network)
    return state.replace(
        start_transfer=transfer if gated else state.start_transfer,
        theta=theta,
        embeddings=embeddings,
        embedding_initialized=state.embedding_initialized.at[task_id].set(True),
        targets=targets,
        target_mask=mask,
        task_id=task_id,
        critic=critic,
        theta_opt_state=_theta_opt_init(opts, theta, config),
        embedding_opt_state=opts.embedding.init(row),
        critic_opt_state=None if critic is None else opts.critic.init(critic),
        **_fresh_log_std(opts, config, state.log_std, from_source),
        **_fresh_heads(opts, config, state.heads, task_id, state.embedding_initialized[task_id],
                       jax.random.fold_in(critic_key, 3), _source_slot(task_id, source), from_source))


def _source_slot(task_id: jax.Array, source: jax.Array | int | None) -> jax.Array:
    """The earlier slot a start begins at: ``source`` clipped into ``[0, task_id - 1]`` (None: the previous)."""
    last = jnp.maximum(task_id - 1, 0)
    return last if source is None else jnp.clip(jnp.asarray(source, jnp.int32), 0, last)


def _start_at_previous(theta: Params, embeddings: jax.Array, targets: jax.Array, task_id: jax.Array,
                       config: HNPPOConfig, key: jax.Array | None = None,
                       reset_output: jax.Array | bool = False, source: jax.Array | int | None = None) -> Params:
    """The head changed (smallest change) so that task ``task_id`` generates the previous task's recorded
    network (with ``reset_output``, a bool or traced flag: its actor output layer at PPO's init, drawn from
    ``key``; with ``task_start="previous-shrink-perturb"``: its actor interpolated toward that draw by
    ``start_keep``; with ``config.critic_start="reset"``: its critic at PPO's init, from the same draw) while every
    earlier task keeps its own (at beta > 0; at beta = 0, the ablation, none is held); unchanged for task 0. ``source`` (None: ``task_id - 1``): the earlier task
    whose recorded network stands in for the previous task's (clipped into ``[0, task_id - 1]``)."""
    kernel, bias = theta["head"]["kernel"], theta["head"]["bias"]
    features = last_hidden(theta, embeddings)
    outputs = features @ kernel + bias
    slots = jnp.arange(embeddings.shape[0])
    # beta = 0 (the ablation) holds no earlier task, here as in the output rule's step.
    earlier = (slots < task_id) & (config.beta > 0)
    current = slots == task_id
    previous = targets[_source_slot(task_id, source)]
    reset_critic = config.critic_start == "reset"
    shrink = config.task_start == "previous-shrink-perturb"
    if reset_critic or shrink or not (isinstance(reset_output, bool) and not reset_output):
        spec = config.hypernet_spec
        fresh = ppo_init_flat(jax.random.PRNGKey(0) if key is None else key, spec)
        critic = critic_mask(spec)
        if shrink:
            keep = config.start_keep
            previous = jnp.where(critic, previous, keep * previous + (1.0 - keep) * fresh)
        reset = output_layer_mask(spec) & reset_output
        if reset_critic:
            reset = reset | critic
        previous = jnp.where(reset, fresh, previous)
    desired = jnp.where(earlier[:, None], targets - outputs, 0.0)
    desired = jnp.where(current[:, None], (previous - outputs[task_id])[None, :], desired)
    d_kernel, d_bias, _ = solve_head_step(features, earlier | current, desired, config.head_ridge)
    moved = {"kernel": kernel + d_kernel, "bias": bias + d_bias}
    head = jax.tree_util.tree_map(lambda new, old: jnp.where(task_id > 0, new, old), moved, theta["head"])
    return {**theta, "head": head}


def task_params(state: HNPPOState, task_id: jax.Array | int, config: HNPPOConfig) -> tuple[Params, Params]:
    """``(actor, critic)`` for task ``task_id``: generated actor (with ``own_log_std``, the current task's
    own log std; evaluation reads only the mean); generated or fresh critic."""
    generated = generate_params(state.theta, state.embeddings[task_id], config.hypernet_spec)
    critic = generated["critic"] if config.generated_critic else state.critic
    head = _task_head(state.heads, task_id) if config.task_heads else None
    return _acting_actor(generated["actor"], state.log_std if config.own_log_std else None, head), critic


def clip_by_joint_norm(grads: Any, max_norm: float) -> tuple[Any, jax.Array]:
    """PyTorch's ``clip_grad_norm_`` over the whole tree: scale by ``max_norm / (norm + 1e-6)`` if < 1.

    Returns ``(clipped, norm_before)``. The 1e-6 (PyTorch's) keeps the clipped norm strictly below
    ``max_norm``, which matters at the paper's 1e-4.
    """
    norm = optax.tree.norm(grads)
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
    return jax.tree_util.tree_map(lambda g: g * scale, grads), norm


def make_update_step(config: HNPPOConfig, loss_fn: LossFn | None = None) -> Callable:
    """Build ``update_step(state, batch) -> (state, metrics)`` for one minibatch.

    ``loss_fn(actor_params, critic_params, batch) -> (loss, aux_dict)``; by default the PPO loss of
    ``config.loss``. ``batch`` is any pytree the loss understands (:class:`ppo.PPOBatch` by default).
    """
    loss_fn = make_ppo_loss(config.loss) if loss_fn is None else loss_fn
    if config.update_rule == "output":
        return _make_output_update_step(config, loss_fn)
    spec = config.hypernet_spec
    opts = make_optimizers(config)

    entries = _penalized_entries(config)

    def objective(theta, embedding, critic, log_std, head, batch):
        generated = generate_params(theta, embedding, spec)
        critic_params = generated["critic"] if config.generated_critic else critic
        return loss_fn(_acting_actor(generated["actor"], log_std, head), critic_params, batch)

    def update_step(state: HNPPOState, batch: Any) -> tuple[HNPPOState, dict]:
        task_id = state.task_id
        embedding = state.embeddings[task_id]

        head = None if state.heads is None else _task_head(state.heads, task_id)
        # 1. loss and gradient over (theta, current embedding, fresh critic, own log std, task head; the
        # last three None where absent).
        (loss, aux), grads = jax.value_and_grad(objective, argnums=(0, 1, 2, 3, 4), has_aux=True)(
            state.theta, embedding, state.critic, state.log_std, head, batch)
        # 2. one joint global-norm clip.
        (g_theta, g_embedding, g_critic, g_log_std, g_head), grad_norm = clip_by_joint_norm(
            grads, config.max_grad_norm)
        clipped_norm = optax.tree.norm((g_theta, g_embedding, g_critic, g_log_std, g_head))

        # 3. the embedding's step.
        emb_update, embedding_opt_state = opts.embedding.update(g_embedding, state.embedding_opt_state, embedding)
        embeddings = state.embeddings.at[task_id].set(embedding + emb_update)

        # 4.-5. lookahead dTheta (theta's optimizer state not advanced) and the regularizer's gradient there.
        # The last slot is never an earlier task (task_id < max_tasks), so the regularizer skips it: a sixth
        # less of its work at six tasks, the same value.
        if config.beta > 0 and config.max_tasks > 1:
            if config.lookahead:
                delta = lookahead_step(opts.theta, g_theta, state.theta_opt_state, state.theta)
            else:
                delta = jax.tree_util.tree_map(jnp.zeros_like, state.theta)
            earlier = slice(0, config.max_tasks - 1)
            reg_loss, g_reg = jax.value_and_grad(output_regularizer)(
                state.theta, delta, state.embeddings[earlier], state.targets[earlier],
                state.target_mask[earlier], task_id, config.beta, spec, entries)
        else:  # beta = 0 (ablation) or a single task: the regularizer is identically zero; skip its cost.
            reg_loss = jnp.zeros((), jnp.float32)
            g_reg = jax.tree_util.tree_map(jnp.zeros_like, state.theta)
        g_theta_total = jax.tree_util.tree_map(jnp.add, g_theta, g_reg)

        # 6. theta's step (and the fresh critic's).
        theta_update, theta_opt_state = opts.theta.update(g_theta_total, state.theta_opt_state, state.theta)
        theta = optax.apply_updates(state.theta, theta_update)
        critic, critic_opt_state = state.critic, state.critic_opt_state
        if not config.generated_critic:
            critic_update, critic_opt_state = opts.critic.update(g_critic, state.critic_opt_state, state.critic)
            critic = optax.apply_updates(state.critic, critic_update)
        log_std, log_std_opt_state = state.log_std, state.log_std_opt_state
        if config.own_log_std:
            log_std_update, log_std_opt_state = opts.log_std.update(g_log_std, state.log_std_opt_state, log_std)
            log_std = optax.apply_updates(log_std, log_std_update)
        heads, head_opt_state = state.heads, state.head_opt_state
        if config.task_heads:
            head_update, head_opt_state = opts.head.update(g_head, state.head_opt_state, head)
            new_head = optax.apply_updates(head, head_update)
            heads = _set_task_head(state.heads, task_id, new_head)

        reg_grad_norm = optax.tree.norm(g_reg)
        finite = (jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(reg_loss)
                  & jnp.isfinite(reg_grad_norm))
        stepped = state.replace(theta=theta, embeddings=embeddings, critic=critic,
                                theta_opt_state=theta_opt_state, embedding_opt_state=embedding_opt_state,
                                critic_opt_state=critic_opt_state, log_std=log_std,
                                log_std_opt_state=log_std_opt_state, heads=heads, head_opt_state=head_opt_state)
        return _guarded(state, stepped, finite, {"loss": loss, **aux, "grad_norm": grad_norm,
                                                 "clipped_grad_norm": clipped_norm, "reg_loss": reg_loss,
                                                 "reg_grad_norm": reg_grad_norm})

    return update_step


def _guarded(state: HNPPOState, stepped: HNPPOState, finite: jax.Array, metrics: dict) -> tuple[HNPPOState, dict]:
    """``stepped`` if the step was finite, else ``state`` unchanged; the skip counted in both outputs."""
    nonfinite = jnp.logical_not(finite).astype(jnp.int32)
    new_state = tree_select(finite, stepped, state).replace(skipped_steps=state.skipped_steps + nonfinite)
    return new_state, {**metrics, "nonfinite": nonfinite}


@struct.dataclass
class HeadSession:
    """The output rule's working state over a run of minibatch steps (one rollout's epochs x minibatches).

    Under ``update_rule="output"`` the hidden layers and embeddings do not move, so every slot's features,
    and with them each step's head change ``aug^T coef``, are linear in the small ``coef``. The session
    keeps the head as it was at :func:`make_head_session`'s ``open``, every slot's generated vector as it is
    now (``outputs``) and the sum of the steps' coefficients (``coef``); ``close`` writes ``aug^T coef`` into
    the head once. Why: the head kernel is ~97% of theta (641 x 10,829 floats for HN-PPO), and a step that
    rewrote it read and wrote ~28 MB per seed per minibatch, several times over (issue "Performance"), for
    a change of rank at most ``max_tasks``.
    """

    agent: HNPPOState        # theta as at open; the optimizer states, critic and counters as now
    aug: jax.Array           # [S, H+1] active slots' [features, 1] (zero rows elsewhere)
    maps: jax.Array          # [3S, S] from a step's desired output changes [S, n] to its coef, every
    #                          slot's output change and the active slots' achieved change (see open)
    outputs: jax.Array       # [S, n_outputs] every slot's generated vector now
    coef: jax.Array          # [S, n_outputs] accumulated: head now = head at open + aug^T coef


def make_head_session(config: HNPPOConfig, loss_fn: LossFn | None = None) -> tuple[Callable, Callable, Callable]:
    """``(open, step, close)`` for ``update_rule="output"``: ``open(state) -> session``, ``step(session,
    batch) -> (session, metrics)`` (one minibatch: PPO's step on the current task's generated network,
    solved into the head with every earlier task held at its target), ``close(session) -> state``.

    ``close(step(open(s), b))`` is :func:`make_update_step`'s step (the same arithmetic); a run of steps
    between one ``open`` and ``close`` gives the same numbers as that many single steps up to float32
    rounding (the head is summed once instead of once per step; tested), at a fraction of the memory
    traffic. A non-finite step is skipped and counted as in the paper rule.
    """
    if config.update_rule != "output":
        raise ValueError(f"make_head_session: only for update_rule='output', not {config.update_rule!r}")
    loss_fn = make_ppo_loss(config.loss) if loss_fn is None else loss_fn
    spec = config.hypernet_spec
    opts = make_optimizers(config)

    def objective(out, critic, batch):
        generated = unflatten_target(out, spec.target, spec.generated_critic)
        critic_params = generated["critic"] if config.generated_critic else critic
        return loss_fn(generated["actor"], critic_params, batch)

    def slots_of(state):
        # The earlier tasks the solve holds at their targets: all of them, or none for beta = 0 (the paper's
        # regularizer-free ablation: their outputs then move with the shared head).
        slots = jnp.arange(state.embeddings.shape[0])
        earlier = jnp.logical_and(state.target_mask, slots < state.task_id) & (config.beta > 0)
        return earlier, slots == state.task_id

    def open_session(state: HNPPOState) -> HeadSession:
        kernel, bias = state.theta["head"]["kernel"], state.theta["head"]["bias"]
        features = last_hidden(state.theta, state.embeddings)  # [S, H], fixed under this rule
        earlier, current = slots_of(state)
        active = earlier | current
        aug = augmented_features(features, active)
        full = augmented_features(features, jnp.ones_like(current))
        # The features are fixed for the whole session, so the head solve is a fixed linear map of a step's
        # desired changes: coef = G^-1 diag(active) desired (head_coefficients' arithmetic, with the Gram
        # matrix factored once here instead of at every step). Its effect on every slot and the change the
        # active slots get are fixed maps too; a step is then one [3S, S] @ [S, n] product.
        eye = jnp.eye(aug.shape[0], dtype=aug.dtype)
        to_coef, gram = head_coefficients(aug, active, eye, config.head_ridge)
        maps = jnp.concatenate([to_coef, (full @ aug.T) @ to_coef, gram @ to_coef], axis=0)
        return HeadSession(agent=state, aug=aug, maps=maps, outputs=features @ kernel + bias,
                           coef=jnp.zeros_like(state.targets))

    def step(session: HeadSession, batch: Any) -> tuple[HeadSession, dict]:
        state = session.agent
        earlier, current = slots_of(state)
        out = session.outputs[state.task_id]
        # 1.-2. PPO's gradient and clip, on the generated network itself (and the fresh critic).
        (loss, aux), grads = jax.value_and_grad(objective, argnums=(0, 1), has_aux=True)(out, state.critic, batch)
        (g_out, g_critic), grad_norm = clip_by_joint_norm(grads, config.max_grad_norm)
        clipped_norm = optax.tree.norm((g_out, g_critic))
        # 4. the generated network's step (PPO's Adam), then the head change that realizes it with every
        # earlier task's output restored to its target: the lookahead regularizer at zero.
        u, theta_opt_state = opts.theta.update(g_out, state.theta_opt_state, out)
        desired = jnp.where(earlier[:, None], state.targets - session.outputs, 0.0)
        desired = jnp.where(current[:, None], u[None, :], desired)
        n_slots = desired.shape[0]
        mapped = session.maps @ desired
        coef, moved, achieved = mapped[:n_slots], mapped[n_slots:2 * n_slots], mapped[2 * n_slots:]
        residual = jnp.where(earlier[:, None], desired - achieved, 0.0)
        n_tasks = jnp.maximum(state.task_id.astype(jnp.float32), 1.0)
        reg_loss = config.beta * jnp.sum(residual * residual) / n_tasks
        restore_norm = jnp.sqrt(jnp.sum(jnp.where(earlier[:, None], desired, 0.0) ** 2))

        critic, critic_opt_state = state.critic, state.critic_opt_state
        if not config.generated_critic:
            critic_update, critic_opt_state = opts.critic.update(g_critic, state.critic_opt_state, state.critic)
            critic = optax.apply_updates(state.critic, critic_update)

        finite = (jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(reg_loss)
                  & jnp.isfinite(restore_norm))
        # Only the small, moving parts are selected by the guard: theta is not touched until close.
        stepped = (session.outputs + moved, session.coef + coef, theta_opt_state, critic,
                   critic_opt_state)
        kept = (session.outputs, session.coef, state.theta_opt_state, state.critic, state.critic_opt_state)
        outputs, coef_sum, theta_opt_state, critic, critic_opt_state = tree_select(finite, stepped, kept)
        nonfinite = jnp.logical_not(finite).astype(jnp.int32)
        agent = state.replace(theta_opt_state=theta_opt_state, critic=critic, critic_opt_state=critic_opt_state,
                              skipped_steps=state.skipped_steps + nonfinite)
        metrics = {"loss": loss, **aux, "grad_norm": grad_norm, "clipped_grad_norm": clipped_norm,
                   "reg_loss": reg_loss, "reg_grad_norm": restore_norm, "nonfinite": nonfinite}
        return session.replace(agent=agent, outputs=outputs, coef=coef_sum), metrics

    def close_session(session: HeadSession) -> HNPPOState:
        state = session.agent
        step = session.aug.T @ session.coef  # [H+1, n]
        head = state.theta["head"]
        theta = {**state.theta, "head": {"kernel": head["kernel"] + step[:-1], "bias": head["bias"] + step[-1]}}
        return state.replace(theta=theta)

    return open_session, step, close_session


def _make_output_update_step(config: HNPPOConfig, loss_fn: LossFn) -> Callable:
    """``update_rule="output"``, one minibatch: a :func:`make_head_session` of one step."""
    open_session, step, close_session = make_head_session(config, loss_fn)

    def update_step(state: HNPPOState, batch: Any) -> tuple[HNPPOState, dict]:
        session, metrics = step(open_session(state), batch)
        return close_session(session), metrics

    return update_step
