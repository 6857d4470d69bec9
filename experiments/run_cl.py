"""Continual-learning study: train a method through a task sequence, evaluate, write results.

    python -m experiments.run_cl --method hnppo --tasks 0-5 --seeds 100,200,300 --preset cpu --protocol adaptive --out runs/NAME

The argument parser and presets around :func:`hnppo_jax.study.run_study` (the study loop, its programs,
checkpoints and outputs live there, for notebooks and other tools to call).

Seeds are vmapped in one program. Per task: an agent/env start, then ``updates // eval_every`` calls of one
compiled chunk program (``eval_every`` PPO updates), each followed by a held-out evaluation (the learning
curve) and a progress line; after the task, row i of the accuracy matrix R and a checkpoint
(``checkpoints/after_task_<i>/``, an orbax checkpoint of the agent states, and ``after_task_<i>.progress.json``).
``--resume`` continues after the last finished task and ends with the same numbers as an uninterrupted run.

R[i][j] (success on task j after training task i): hnppo / hnppo-fc use the embedding of task min(i, j),
ppo-stored its stored network of task min(i, j); ppo-finetune the current agent; ppo and hnppo-fresh (a new agent per task) the agent trained on task j
when j <= i and the current agent when j > i (``--per-task-eval own``), or the current agent (trained on
task i) everywhere (``--per-task-eval current``, the default: the reading that gives the paper's PPO its
REM of 0.29; with ``own`` these methods cannot forget by construction).

Outputs in ``--out``: study.json (the study's identity), results.json, curves.csv, curves.png,
accuracy_matrix.png, checkpoints/.

Scale out (docs/SCALING.md): ``--devices N`` shards the seed axis of every program over N devices; with
``HNPPO_COORDINATOR`` / ``HNPPO_NUM_PROCESSES`` / ``HNPPO_PROCESS_ID`` set (or ``HNPPO_DISTRIBUTED=1`` under
SLURM and the like), each process joins one ``jax.distributed`` run, and process 0 writes the files.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import sys
from pathlib import Path


from experiments.presets import PRESETS
from hnppo_jax.hnppo import CRITIC_STARTS, GATED_STARTS, TASK_STARTS
from hnppo_jax.hypernet import HNET_INITS
from hnppo_jax.protocol import PROTOCOLS

METHOD_CHOICES = ("ppo", "ppo-finetune", "ppo-stored", "hnppo-fresh", "hnppo", "hnppo-fc", "hnppo-fc-beta0")


# --------------------------------------------------------------------------------------------- parsing


def parse_tasks(text: str) -> tuple[int, ...]:
    from door_mjx.tasks import NUM_TASKS

    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-")
                a, b = int(a), int(b)
                if b < a:
                    raise argparse.ArgumentTypeError(f"bad task range {part!r}")
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tasks must look like '0-5' or '0,2,3', got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("--tasks is empty")
    bad = [t for t in out if not 0 <= t < NUM_TASKS]
    if bad:
        raise argparse.ArgumentTypeError(f"task ids must be in [0, {NUM_TASKS}), got {bad}")
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"task ids must not repeat, got {out}")
    return tuple(out)


def parse_seeds(text: str) -> tuple[int, ...]:
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("--seeds is empty")
    try:
        seeds = tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds must be comma-separated ints, got {text!r}") from None
    if any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds must not repeat, got {seeds}")
    return seeds


def parse_updates(text: str) -> tuple[int, ...]:
    """``"144"`` -> (144,); ``"144,144,216,216,216,216"`` -> one per task id."""
    from door_mjx.tasks import NUM_TASKS

    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int or {NUM_TASKS} comma-separated ints, got {text!r}") from None
    if len(values) not in (1, NUM_TASKS):
        raise argparse.ArgumentTypeError(f"expected one value or {NUM_TASKS} (one per task id 0-{NUM_TASKS - 1}), "
                                         f"got {len(values)}")
    return values


def build_parser() -> argparse.ArgumentParser:
    from hnppo_jax.protocol import RESTART_CHECKS, RESTART_SOURCES

    p = argparse.ArgumentParser(prog="python -m experiments.run_cl", description=__doc__.split("\n")[0])
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHOD_CHOICES)}")
    p.add_argument("--tasks", type=parse_tasks, default=parse_tasks("0-5"), help="'0-5' or '0,2,3'")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1"), help="e.g. 1,27182,31415")
    p.add_argument("--preset", default="cpu", help=f"one of {', '.join(PRESETS)} (default cpu)")
    p.add_argument("--protocol", default=None,
                   help=f"the task protocol, one of {', '.join(PROTOCOLS)} (hnppo_jax/protocol.py): paper (the "
                        "preset's fixed budgets, no schedule) or adaptive (budget scale, early end at 0.9 with "
                        "the budget carried, stall restarts, critic reset); the same for every method; "
                        "adaptive-embedding (adaptive for a hypernetwork that starts a task by its embedding: "
                        "--task-start previous-embedding, e.g. the compact preset); adaptive-by-door and "
                        "adaptive-embedding-by-door (the same with the restart start chosen by the kind of door: a "
                        "pull door keeps an earlier network whole, a push door resets it; docs/DECISIONS.md, H18); "
                        "adaptive-embedding-push-reset (a chunked network with --task-heads: a push door restarts "
                        "at the previous embedding with a fresh head, a pull door at a drawn one; H19); "
                        "adaptive-embedding-output-reset (a full-size hypernetwork under the paper rule: a push "
                        "door restarts at the previous network with its output layer reset, a pull door at a "
                        "drawn embedding; H20). Default: the preset's (cpu: adaptive; paper-full: "
                        "adaptive-embedding-output-reset; paper, smoke: paper), or with --resume the one the "
                        "study ran")
    p.add_argument("--out", required=True, type=Path, help="the study's folder (study.json, checkpoints, results)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted study in --out")
    p.add_argument("--branch-from", type=Path, default=None,
                   help="start --out from this study's checkpoint after --branch-after: allowed when the configs "
                        "differ only in the schedule (restart, early end) and it would have decided the same on "
                        "those tasks (hnppo_jax.branch); the rest trains under this study's schedule")
    p.add_argument("--branch-after", type=int, default=None, help="with --branch-from: the task position K")
    g = p.add_argument_group("overrides (default: the preset's / the method's)")
    g.add_argument("--updates-per-task", type=parse_updates, default=None,
                   help="PPO updates per task before the protocol's budget scale: one int for every task, or one "
                        "per task id 0-5 (e.g. 144,144,216,216,216,216)")
    g.add_argument("--restart-every", type=int, default=None,
                   help="protocol override: a stall restart after every N-th chunk of a task but the last for a "
                        "seed whose training success is below --restart-below (0: off)")
    g.add_argument("--restart-below", type=float, default=None,
                   help="protocol override: the training success below which a seed restarts (default 0.01)")
    g.add_argument("--restart-check", choices=RESTART_CHECKS, default=None,
                   help="protocol override: what the stall check reads, the window's last chunk (last) or its best "
                        "(window-best: restart only where every chunk of the window is below --restart-below)")
    g.add_argument("--restart-start", choices=TASK_STARTS, default=None,
                   help="protocol override: the task start a stall restart begins with (default: the method's own)")
    g.add_argument("--restart-source", choices=RESTART_SOURCES, default=None,
                   help="protocol override: the network a stall restart starts from: the previous task's "
                        "(previous); restart K at position p from position (p - 1 - K) mod p's (earlier); or "
                        "restart 1 with --restart-start at the previous network and restart K >= 2 with the "
                        "method's own start at position (p - K) mod p's (reset-then-earlier)")
    g.add_argument("--pull-restart-start", choices=TASK_STARTS, default=None,
                   help="protocol override: at a door that opens toward the robot, every stall restart begins "
                        "with this start at an earlier network (restart 1 the previous task's, restart K >= 2 "
                        "position (p - K) mod p's; drawn: a new network), and --restart-start/--restart-source rule "
                        "the push doors")
    g.add_argument("--end-task-at", type=_rate_or_off, default=None,
                   help="protocol override: end a task after the first chunk in which every seed's training "
                        "success is at least P ('off': every task runs its whole budget)")
    g.add_argument("--no-schedule", action="store_true", help=argparse.SUPPRESS)  # gone: a migration message
    g.add_argument("--carry-budget", action=argparse.BooleanOptionalAction, default=None,
                   help="protocol override, with --end-task-at: the chunks a task leaves unspent are added to "
                        "the next task's budget")
    g.add_argument("--critic-reset", action=argparse.BooleanOptionalAction, default=None,
                   help="protocol override: a new task's critic starts at a fresh PPO init (hnppo, ppo-finetune)")
    help_of = {"--num-envs": "parallel training envs", "--rollout-steps": "policy steps per env per update",
               "--steps-per-task": "policy steps per task (rounded up to whole evaluation periods), instead of "
                                   "--updates-per-task",
               "--epochs": "passes over each rollout", "--minibatches": "minibatches per epoch",
               "--eval-every": "updates per evaluation period (the learning curve's and the host loop's chunk)",
               "--eval-worlds": "held-out worlds per evaluation", "--episode-length": "policy steps per episode",
               "--beta": "HN-PPO's output-regularizer weight", "--lr": "learning rate (PPO's Adam, or HN-PPO's)",
               "--max-grad-norm": "gradient clip (global norm)", "--clip": "PPO ratio clip",
               "--ent-coef": "entropy bonus weight", "--vf-coef": "value loss weight", "--adam-eps": "Adam epsilon",
               "--gamma": "discount", "--gae-lambda": "GAE lambda", "--reward-clip": "normalized reward clip",
               "--embedding-dim": "HN-PPO task embedding size", "--critic-lr": "hnppo-fc's fresh critic's rate",
               "--head-lr": "HN-PPO (paper rule): the hypernetwork head's rate",
               "--head-bias-lr": "HN-PPO (paper rule): the head bias's rate",
               "--hidden-lr": "HN-PPO (paper rule): the hidden layers' rate",
               "--embedding-lr": "HN-PPO (paper rule): the embeddings' rate",
               "--mean-bound-coef": "penalty on policy means outside the action box (0: off)",
               "--eval-seed": "the held-out worlds' seed", "--world-seed": "the training worlds' seed"}
    for flag, typ in [("--num-envs", int), ("--rollout-steps", int),
                      ("--steps-per-task", int), ("--epochs", int), ("--minibatches", int),
                      ("--eval-every", int), ("--eval-worlds", int), ("--episode-length", int),
                      ("--beta", float), ("--lr", float), ("--max-grad-norm", float), ("--clip", float),
                      ("--ent-coef", float), ("--vf-coef", float), ("--adam-eps", float), ("--gamma", float),
                      ("--gae-lambda", float), ("--reward-clip", float), ("--embedding-dim", int),
                      ("--critic-lr", float), ("--head-lr", float), ("--head-bias-lr", float),
                      ("--hidden-lr", float), ("--embedding-lr", float), ("--mean-bound-coef", float),
                      ("--eval-seed", int), ("--world-seed", int)]:
        g.add_argument(flag, type=typ, default=None, help=help_of[flag])
    g.add_argument("--noise-correlation", type=float, default=None,
                   help="exploration noise: lag-1 correlation rho in [0, 1) of each env's AR(1) noise within an "
                        "episode (0: independent per step, the reference; TrainConfig.noise_correlation)")
    g.add_argument("--hnet-init", choices=HNET_INITS, default=None,
                   help="HN-PPO's hypernetwork init: torch (the reference), bias (head emits PPO's init), hyperfan, "
                        "ppo-solve (chunked: the head solved so the first task starts at PPO's init)")
    g.add_argument("--update-rule", choices=("paper", "output"), default=None,
                   help="HN-PPO's step: paper (Adam on every hypernetwork weight + lookahead regularizer) or "
                        "output (PPO's Adam on the generated network, solved into the head with earlier "
                        "tasks held; hnppo_jax/head_step.py)")
    g.add_argument("--value-loss", choices=("max", "clipped_mse"), default=None,
                   help="value loss: max (PPO's) or clipped_mse (the HN-PPO reference's)")
    g.add_argument("--task-start", choices=TASK_STARTS, default=None,
                   help="HN-PPO: a new task's generated network starts where its drawn embedding maps (drawn, "
                        "the reference), at the previous task's network (previous; head solve, earlier tasks held at beta > 0), there "
                        "with the actor's output layer at PPO's init (previous-output-reset), the previous actor shrunk "
                        "toward a fresh init by --start-keep (previous-shrink-perturb), or, per seed, previous "
                        "when that network already opens the new door on training worlds, else the output reset "
                        "(transfer-gated); for a hypernetwork that starts by its embedding: the previous task's "
                        "embedding (previous-embedding), or per seed that one when the previous network opens "
                        "the new door, else a drawn one (embedding-gated)")
    g.add_argument("--critic-start", choices=CRITIC_STARTS, default=None,
                   help="hnppo: the generated critic's start at a new task, previous or reset: the same as "
                        "--no-critic-reset / --critic-reset")
    g.add_argument("--start-keep", type=float, default=None,
                   help="previous-shrink-perturb start (--task-start or --restart-start): the previous actor's "
                        "share, the rest a fresh PPO init draw (default 0.5; HNPPOConfig.start_keep)")
    g.add_argument("--transfer-threshold", type=float, default=None,
                   help="gated starts (transfer-gated, embedding-gated): the previous network's success on the "
                        "new task (fresh training worlds) at or above which it is kept (default 0.5)")
    g.add_argument("--chunk-size", type=int, default=None,
                   help="HN-PPO: a chunked hypernetwork emitting this many target numbers per chunk (0: one output "
                        "layer for all, the reference; chunked takes the paper rule, the torch init and the drawn "
                        "start; hnppo_jax/hypernet.py)")
    g.add_argument("--chunk-embedding-dim", type=int, default=None, help="HN-PPO, chunked: the chunk embeddings' size")
    g.add_argument("--base-vector", action="store_true", default=None,
                   help="HN-PPO, chunked: a trainable base vector, one number per generated number, added to the "
                        "chunks' output (with --hnet-init bias: the base is PPO's init; docs/DECISIONS.md, H9)")
    g.add_argument("--own-log-std", action="store_true", default=None,
                   help="HN-PPO, paper rule: the current task's log std is a trainable vector of its own, at PPO's "
                        "init (std 1) at every task start and restart, in place of the generated one (the kept "
                        "networks are evaluated by their mean; docs/DECISIONS.md, H11)")
    g.add_argument("--task-heads", action="store_true", default=None,
                   help="HN-PPO, paper rule: each task's actor mean layer is its own, stored per task, at PPO's "
                        "init at the task's start and every restart; the hypernetwork generates the rest "
                        "(docs/DECISIONS.md, H15)")
    g.add_argument("--hypernet-hidden", type=_widths, default=None,
                   help="HN-PPO: the hypernetwork's hidden widths, e.g. 640,640 (the reference) or 64,64")
    g.add_argument("--adam-flavor", choices=("torch", "optax"), default=None,
                   help="HN-PPO's Adam: torch (the reference, eps before bias correction) or optax")
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                   help="physics: MJX-JAX, or MuJoCo C inside the compiled program; auto = mujoco on CPU, mjx on GPU")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo C threads (0: all cores)")
    p.add_argument("--devices", type=int, default=1,
                   help="split the seeds over this many devices (a multiple of it seeds; in a multi-process run, "
                        "the devices of all processes; docs/SCALING.md). Each seed keeps its keys; the rounding, like a "
                        "change of the seed list, is the layout's")
    p.add_argument("--per-task-eval", choices=("own", "current"), default="current",
                   help="ppo/hnppo-fresh: evaluate earlier tasks with the current agent (default) or their own")
    p.add_argument("--compile-cache", default=os.environ.get("HNPPO_JAX_CACHE"),
                   help="JAX persistent compilation cache dir (default $HNPPO_JAX_CACHE; none if unset)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--no-tensorboard", action="store_true",
                   help="write no TensorBoard curves (default: per-seed scalars at every chunk and the R matrix "
                        "after every task into --out/tensorboard; `tensorboard --logdir OUT` shows them)")
    p.add_argument("--stop-after-task", type=int, default=None, help=argparse.SUPPRESS)  # tests: interrupt
    return p


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"widths must be positive, got {text!r}")
    return widths


def _rate_or_off(text: str):
    """--end-task-at's type: a success rate, or 'off' (no early end, whatever the preset's schedule says)."""
    if text == "off":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--end-task-at takes a success rate or 'off', got {text!r}") from None


def _positive(parser, name, value):
    if value is not None and (value <= 0):
        parser.error(f"--{name} must be positive, got {value}")


def preset_hnppo_config(preset) -> "HNPPOConfig":
    """HNPPOConfig's defaults (the paper's) with the preset's HN-PPO optimizer values put in."""
    from hnppo_jax.hnppo import HNPPOConfig

    values = {"adam_flavor": preset.hnppo_adam_flavor, "lr": preset.hnppo_lr,
              "max_grad_norm": preset.hnppo_max_grad_norm, "beta": preset.hnppo_beta,
              "critic_lr": preset.hnppo_critic_lr, "head_lr": preset.hnppo_head_lr,
              "head_bias_lr": preset.hnppo_head_bias_lr, "hidden_lr": preset.hnppo_hidden_lr,
              "embedding_lr": preset.hnppo_embedding_lr,
              "hnet_init": preset.hnppo_hnet_init, "update_rule": preset.hnppo_update_rule,
              "task_start": preset.hnppo_task_start, "loss": preset.hnppo_loss,
              "chunk_size": preset.hnppo_chunk_size, "hypernet_hidden": preset.hnppo_hypernet_hidden,
              "base_vector": preset.hnppo_base_vector, "own_log_std": preset.hnppo_own_log_std,
              "task_heads": preset.hnppo_task_heads}
    return HNPPOConfig(**{k: v for k, v in values.items() if v is not None})


def build_config(args, parser):
    """TrainConfig from preset + flags; every problem is a parser.error (nothing compiled or written)."""
    from door_mjx.env import EnvConfig
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.ppo_agent import PPOAgentConfig
    from hnppo_jax.train import HN_METHODS, TrainConfig

    if args.method not in METHOD_CHOICES:
        parser.error(f"unknown method {args.method!r}; choose one of {', '.join(METHOD_CHOICES)}")
    if args.preset not in PRESETS:
        parser.error(f"unknown preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    if args.updates_per_task is not None and min(args.updates_per_task) <= 0:
        parser.error(f"--updates-per-task must be positive, got {','.join(map(str, args.updates_per_task))}")
    for name in ("num_envs", "rollout_steps", "steps_per_task", "epochs", "minibatches",
                 "eval_every", "eval_worlds", "episode_length", "lr", "max_grad_norm", "clip", "gamma",
                 "reward_clip", "embedding_dim"):
        _positive(parser, name.replace("_", "-"), getattr(args, name))
    if args.updates_per_task is not None and args.steps_per_task is not None:
        parser.error("give --updates-per-task or --steps-per-task, not both")
    method = args.method
    beta = args.beta
    if method == "hnppo-fc-beta0":
        if beta not in (None, 0.0):
            parser.error("hnppo-fc-beta0 is hnppo-fc with --beta 0; do not pass another --beta")
        method, beta = "hnppo-fc", 0.0
    pre = PRESETS[args.preset]
    pick = lambda v, d: d if v is None else v
    num_envs = pick(args.num_envs, pre.num_envs)
    rollout = pick(args.rollout_steps, pre.rollout_steps)
    eval_every = pick(args.eval_every, pre.eval_every)
    try:
        protocol = resolve_protocol(args, method)
    except ValueError as exc:
        parser.error(str(exc))
    ups = pre.updates_per_task
    if args.updates_per_task is not None:
        ups = args.updates_per_task * (len(ups) if len(args.updates_per_task) == 1 else 1)
    elif args.steps_per_task is not None:  # rounded up to whole updates, then to whole eval periods
        n = math.ceil(args.steps_per_task / (num_envs * rollout))
        ups = (math.ceil(n / eval_every) * eval_every,) * len(ups)
    ups = protocol.budgets(tuple(ups), eval_every)
    try:
        env_kw = {}
        if args.world_seed is not None:
            env_kw["world_seed"] = args.world_seed
        if args.threads < 0:
            parser.error(f"--threads must be >= 0, got {args.threads}")
        # Record the concrete backend in the study (a resumed study keeps its physics).
        env_kw["backend"] = EnvConfig(backend=args.backend).resolved_backend()
        env_kw["threads"] = args.threads
        env = EnvConfig(episode_length=pick(args.episode_length, pre.episode_length), **env_kw)
        hn_default, ppo_default = preset_hnppo_config(pre), PPOAgentConfig()
        hn_loss = dataclasses.replace(
            hn_default.loss, clip_eps=pick(args.clip, hn_default.loss.clip_eps),
            ent_coef=pick(args.ent_coef, hn_default.loss.ent_coef), vf_coef=pick(args.vf_coef, hn_default.loss.vf_coef),
            value_loss=pick(args.value_loss, hn_default.loss.value_loss),
            mean_bound_coef=pick(args.mean_bound_coef, hn_default.loss.mean_bound_coef))
        hn_only = {"--beta": beta, "--embedding-dim": args.embedding_dim, "--adam-flavor": args.adam_flavor,
                   "--chunk-size": args.chunk_size, "--chunk-embedding-dim": args.chunk_embedding_dim,
                   "--base-vector": args.base_vector, "--hypernet-hidden": args.hypernet_hidden,
                   "--critic-lr": args.critic_lr, "--head-lr": args.head_lr, "--hnet-init": args.hnet_init,
                   "--update-rule": args.update_rule, "--head-bias-lr": args.head_bias_lr,
                   "--hidden-lr": args.hidden_lr, "--embedding-lr": args.embedding_lr,
                   "--task-start": args.task_start, "--transfer-threshold": args.transfer_threshold,
                   "--critic-start": args.critic_start, "--own-log-std": args.own_log_std,
                   "--task-heads": args.task_heads}
        given = [flag for flag, v in hn_only.items() if v is not None]
        if method not in HN_METHODS and given:
            parser.error(f"{'/'.join(given)} apply to the hnppo methods, not {method}")
        hn = dataclasses.replace(
            hn_default, lr=pick(args.lr, hn_default.lr), beta=pick(beta, hn_default.beta),
            max_grad_norm=pick(args.max_grad_norm, hn_default.max_grad_norm),
            adam_eps=pick(args.adam_eps, hn_default.adam_eps),
            adam_flavor=pick(args.adam_flavor, hn_default.adam_flavor),
            critic_lr=pick(args.critic_lr, hn_default.critic_lr),
            # the paper rule's rates do not apply to the output rule: a preset's give way to --update-rule output
            **{name: pick(getattr(args, name), None if args.update_rule == "output" else getattr(hn_default, name))
               for name in ("head_lr", "head_bias_lr", "hidden_lr", "embedding_lr")},
            hnet_init=pick(args.hnet_init, hn_default.hnet_init),
            update_rule=pick(args.update_rule, hn_default.update_rule),
            task_start=pick(args.task_start, hn_default.task_start),
            critic_start="reset" if method == "hnppo" and protocol.critic_reset else hn_default.critic_start,
            transfer_threshold=pick(args.transfer_threshold, hn_default.transfer_threshold),
            start_keep=pick(args.start_keep, hn_default.start_keep),
            embedding_dim=pick(args.embedding_dim, hn_default.embedding_dim), loss=hn_loss,
            chunk_size=pick(args.chunk_size, hn_default.chunk_size),
            chunk_embedding_dim=pick(args.chunk_embedding_dim, hn_default.chunk_embedding_dim),
            base_vector=pick(args.base_vector, hn_default.base_vector),
            own_log_std=pick(args.own_log_std, hn_default.own_log_std),
            task_heads=pick(args.task_heads, hn_default.task_heads),
            **({} if args.hypernet_hidden is None else {"hypernet_hidden": args.hypernet_hidden}))
        if args.transfer_threshold is not None and hn.task_start not in GATED_STARTS:
            parser.error(f"--transfer-threshold applies to a gated --task-start ({', '.join(GATED_STARTS)}), "
                         f"not {hn.task_start!r}")
        if args.start_keep is not None and "previous-shrink-perturb" not in (hn.task_start, protocol.restart_start):
            parser.error("--start-keep applies to the previous-shrink-perturb start (--task-start or "
                         f"--restart-start), not {hn.task_start!r}")
        ppo_loss = dataclasses.replace(
            ppo_default.loss, clip_eps=pick(args.clip, ppo_default.loss.clip_eps),
            ent_coef=pick(args.ent_coef, ppo_default.loss.ent_coef),
            vf_coef=pick(args.vf_coef, ppo_default.loss.vf_coef),
            value_loss=pick(args.value_loss, ppo_default.loss.value_loss),
            mean_bound_coef=pick(args.mean_bound_coef, ppo_default.loss.mean_bound_coef))
        ppo = dataclasses.replace(
            ppo_default, lr=pick(args.lr, ppo_default.lr),
            max_grad_norm=pick(args.max_grad_norm, ppo_default.max_grad_norm),
            adam_eps=pick(args.adam_eps, ppo_default.adam_eps), loss=ppo_loss)
        config = TrainConfig(
            method=method, env=env, hnppo=hn, ppo=ppo, num_envs=num_envs, rollout_steps=rollout,
            updates_per_task=ups, epochs=pick(args.epochs, pre.epochs),
            minibatches=pick(args.minibatches, pre.minibatches), eval_every=eval_every,
            eval_worlds=pick(args.eval_worlds, pre.eval_worlds), gamma=pick(args.gamma, 0.99),
            gae_lambda=pick(args.gae_lambda, 0.95), reward_clip=pick(args.reward_clip, 10.0),
            eval_seed=pick(args.eval_seed, 0), noise_correlation=pick(args.noise_correlation, 0.0),
            protocol=protocol)
    except ValueError as exc:
        parser.error(str(exc))
    return config


PROTOCOL_FLAGS = {"restart_every": "--restart-every", "restart_below": "--restart-below",
                  "restart_check": "--restart-check", "restart_start": "--restart-start",
                  "restart_source": "--restart-source", "pull_restart_start": "--pull-restart-start",
                  "end_task_at": "--end-task-at",
                  "carry_budget": "--carry-budget", "critic_reset": "--critic-reset"}


def resolve_protocol(args, method: str):
    """The study's TaskProtocol: ``--protocol`` (default adaptive; with --resume and no --protocol, the one
    recorded in --out), as ``method`` takes it, with the override flags applied (then named by
    :func:`hnppo_jax.protocol.identify`: ``custom`` unless it equals a named one). ValueError, one line."""
    from hnppo_jax.protocol import RESTART_OFF, identify, named

    if args.no_schedule:
        raise ValueError("--no-schedule is gone: the task protocol is chosen with --protocol (paper: the preset's "
                         "fixed budgets and no schedule)")
    if args.protocol is not None:
        base = named(args.protocol)
    elif args.resume and (args.out / "study.json").is_file():
        base = recorded_protocol(args.out)
    else:
        base = named(PRESETS[args.preset].protocol)
    protocol = base.for_method(method)
    changes = {}
    for field, flag in PROTOCOL_FLAGS.items():
        value = getattr(args, field, None)
        if value is not None:
            changes[field] = value
    if args.critic_start is not None:
        if method != "hnppo":
            raise ValueError(f"--critic-start applies to hnppo, not {method}")
        changes.setdefault("critic_reset", args.critic_start == "reset")
    if changes.get("end_task_at") == "off":  # off takes the carried budget with it
        changes["end_task_at"] = None
        changes.setdefault("carry_budget", False)
    if changes.get("restart_every") == 0:  # a restart turned off takes its settings with it
        changes.update({k: v for k, v in RESTART_OFF.items() if k not in changes})
    if not changes:
        return protocol
    protocol = dataclasses.replace(protocol, name="custom", **changes)
    return dataclasses.replace(protocol, name=identify(protocol, method))


def recorded_protocol(out: Path):
    """The protocol a study folder's study.json ran (a record from before the protocol was one object is
    read through :func:`hnppo_jax.protocol.from_legacy`)."""
    from hnppo_jax.protocol import from_legacy, protocol_from_dict

    try:
        cfg = json.loads((out / "study.json").read_text())["config"]
        return protocol_from_dict(from_legacy(cfg)["protocol"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--resume: {out}/study.json records no protocol this version can read ({exc})") from None


def config_record(config, args) -> dict:
    """The study's identity (what --resume compares); JSON-normalized."""
    from hnppo_jax.study import study_record

    return study_record(config, args.tasks, args.seeds, args.per_task_eval, method=args.method, preset=args.preset)


# --------------------------------------------------------------------------------------------- main


def _check_out(out: Path, record: dict, resume: bool, parser) -> None:
    study = out / "study.json"
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a directory")
    if study.exists():
        try:
            old = json.loads(study.read_text())
        except (OSError, ValueError):
            parser.error(f"--out {out} holds an unreadable study.json; choose another --out")
        from hnppo_jax.study import study_identity

        old, new = study_identity(old), study_identity(record)
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            if "config" in diff and isinstance(old.get("config"), dict) and isinstance(new.get("config"), dict):
                oc, nc = old["config"], new["config"]  # name the config's own fields that differ
                diff = [d for d in diff if d != "config"] + sorted(
                    f"config.{k}" for k in set(oc) | set(nc) if oc.get(k) != nc.get(k))
            old_p, new_p = old["config"].get("protocol", {}), new["config"].get("protocol", {})
            if isinstance(old_p, dict) and isinstance(new_p, dict) and old_p.get("name") != new_p.get("name"):
                parser.error(f"--out {out} ran protocol {old_p.get('name')!r}, not {new_p.get('name')!r}: resume it "
                             "with --resume and no --protocol (or choose another --out)")
            hint = ("; a study run before the task protocol was one object repeats with --protocol paper and the "
                    "protocol override flags" if any(d.startswith(("config.protocol", "config.updates")) for d in diff)
                    else "")
            parser.error(f"--out {out} holds a different study (differs in {', '.join(diff)}); "
                         f"choose another --out{hint}")
        if not resume:
            parser.error(f"--out {out} already holds this study; pass --resume to continue it or choose another --out")
    elif out.is_dir() and any(not p.name.endswith(".tmp") for p in out.iterdir()) and not resume:
        parser.error(f"--out {out} is not empty and holds no study; choose another --out")



def run(config, args, log=print, record: dict | None = None, on_progress=None) -> dict:
    """The study that ``args`` names (its --out, --resume, --stop-after-task, --per-task-eval, --devices);
    ``record``: its record (default :func:`config_record`); ``on_progress``: run_study's event callback."""
    from hnppo_jax.layout import SeedLayout
    from hnppo_jax.study import run_study

    return run_study(config, args.tasks, args.seeds, args.out, resume=args.resume,
                     per_task_eval=args.per_task_eval, stop_after_task=args.stop_after_task,
                     record=record or config_record(config, args), label=args.method, log=log,
                     on_progress=on_progress, layout=SeedLayout(args.devices))


def progress_callbacks(args, log):
    """``(log, on_progress, close)``: TensorBoard curves into --out/tensorboard (unless --no-tensorboard; the
    writing process only) and, on a terminal without --quiet, a tqdm bar over the policy steps with the
    plain lines printed above it."""
    from hnppo_jax import study as study_lib

    tb = None
    if not args.no_tensorboard and study_lib.is_writer():
        from hnppo_jax.tensorboard import TensorBoardLog

        tb = TensorBoardLog(args.out / "tensorboard", args.seeds)
    bar = None
    if not args.quiet and sys.stdout.isatty():
        from tqdm import tqdm

        bar = tqdm(total=None, unit=" steps", desc=args.method, dynamic_ncols=True, leave=True)
        log = bar.write

    def on_progress(event):
        if tb is not None:
            tb(event)
        if bar is not None and event["kind"] in ("start", "chunk"):
            bar.total = event.get("total_env_steps", bar.total)
            bar.n = event["env_steps"]
            bar.refresh()

    def close():
        if tb is not None:
            tb.close()
        if bar is not None:
            bar.close()

    on_progress.bar = bar  # (None without one)
    return log, on_progress, close


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.devices < 1:
        parser.error(f"--devices must be >= 1, got {args.devices}")
    from hnppo_jax.layout import SeedLayout, initialize_distributed

    try:
        initialize_distributed()  # before anything starts a JAX backend
    except ValueError as exc:
        parser.error(str(exc))
    config = build_config(args, parser)
    record = config_record(config, args)
    if (args.branch_from is None) != (args.branch_after is None):
        parser.error("--branch-from and --branch-after go together")
    if args.branch_from is not None and args.resume:
        parser.error("--branch-from starts a new study; --resume continues one (a branch resumes with --resume alone)")
    _check_out(args.out, record, args.resume, parser)
    if args.resume and (args.out / "study.json").is_file():  # a resumed branch keeps where it came from
        old = json.loads((args.out / "study.json").read_text())
        if "branched_from" in old:
            record["branched_from"] = old["branched_from"]
    try:  # the library's own layout check, here so that a bad layout is a usage error
        SeedLayout(args.devices).check(len(args.seeds))
    except ValueError as exc:
        parser.error(str(exc))
    if args.branch_from is not None:
        from hnppo_jax.branch import BranchError, branch_study

        try:
            record = branch_study(args.branch_from, args.branch_after, args.out, config, record)
        except BranchError as exc:
            parser.error(str(exc))
        args.resume = True
    import jax

    # The host waits for every chunk anyway: run programs synchronously, one at a time. (The hang once
    # blamed on async dispatch was a batched LAPACK QR deadlocking the 2-thread pool; see
    # hnppo_jax.networks.orthogonal.)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    log = (lambda *a, **k: None) if args.quiet else functools.partial(print, flush=True)
    from hnppo_jax.study import CheckpointError, StudyWriteError

    log, on_progress, close = progress_callbacks(args, log)
    try:
        return run(config, args, log, record, on_progress)
    except CheckpointError as exc:  # nothing was changed in --out: the damaged files are left for a look
        parser.error(f"--resume: {exc}")
    except StudyWriteError as exc:  # a full disk: what finished is on disk, the message says how to go on
        parser.exit(1, f"{parser.prog}: error: {exc}\n")
    finally:
        close()


if __name__ == "__main__":
    main(sys.argv[1:])
